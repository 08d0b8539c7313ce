"""Plumbing every node package shares: ROS parameters from frozen config dataclasses (params.py)
and the node entry points and executors (runtime.py). Imports rclpy and msgs_py; nothing else of
this project."""
