"""The topic contract of the CEA stack: names, QoS, the env spec and message codecs.

Pure functions over standard ROS 2 message types; no node code lives here.
"""
