# sumo-rl: sumo-rl's default task, the one the CEA paper describes. Its observation, the
# diff-waiting-time reward, a change every 10 s and one demand for every episode, under our
# protocol (new SUMO seeds every episode). Every learner trails the signal's own program on it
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
