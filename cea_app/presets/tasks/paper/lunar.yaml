# paper: the CEA paper's experiment as its authors' scripts run it. The continuous Lunar lander as
# DDPG.py in their repository runs it: new episodes every time (their DDPG resets without a seed).
# The agent's settings are in presets/algos/ddpg.yaml under paper; docs/paper_protocol.md lists
# each and the defects it keeps.
# A ROS 2 parameters file too: cea-bridge --ros-args --params-file paper/lunar.yaml
bridge:
  ros__parameters:
    env: lunar
    episode_seeds: varied
