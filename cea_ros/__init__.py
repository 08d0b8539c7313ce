"""CEA agent: the pure algorithm core and the ROS 2 node shells."""
