# sumo-rl: sumo-rl's default task, which the CEA paper describes (its observation, the
# diff-waiting-time reward, a change every 10 s, one demand for every episode), under our protocol
# (new traffic every episode). Every learner trails the signal's own program on it
# (docs/results.md); the default comparison grid runs it.
# A ROS 2 parameters file too: cea-bridge --ros-args --params-file sumo-rl/sumo.yaml
bridge:
  ros__parameters:
    env: sumo
    observation: default
    reward: diff-waiting-time
    action_mask: false
    detection_m: 150.0
    demand_per_episode: false
