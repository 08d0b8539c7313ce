"""ROS 2 node shells around the core: agent and trainer."""
