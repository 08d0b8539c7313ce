# paper: the CEA paper's experiment as its authors' scripts run it. Highway as highway_RDQN.py in
# their repository runs it: highway-fast-v0 with 4 lanes, density 2 and 100 decisions an episode
# (the backend's defaults), and every episode replays the scenario of the run's seed. The agent's
# settings are in presets/algos/ under paper; docs/paper_protocol.md lists each and the defects it
# keeps.
# A ROS 2 parameters file too: cea-bridge --ros-args --params-file paper/highway.yaml
bridge:
  ros__parameters:
    env: highway
    episode_seeds: fixed
