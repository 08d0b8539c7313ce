# paper: the SUMO task as the CEA paper describes it (sumo-rl's default observation, the
# diff-waiting-time reward, a change every 10 s, one demand for every episode). Every learner trails
# the signal's own program on it (docs/results.md); the paper's comparison grid runs it.
# A ROS 2 parameters file too: cea-bridge --ros-args --params-file paper.yaml
bridge:
  ros__parameters:
    env: sumo
    observation: default
    reward: diff-waiting-time
    action_mask: false
    detection_m: 150.0
    demand_per_episode: false
