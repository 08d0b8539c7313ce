# congested: the traffic task at twice the project's demand (8000 vehicles instead of 4000).
# A ROS 2 parameters file too: cea-bridge --ros-args --params-file congested/sumo.yaml
bridge:
  ros__parameters:
    env: sumo
    observation: traffic
    action_mask: true
    reward: halting
    min_phase: 20
    detection_m: 300.0
    demand_per_episode: true
    demand_scale: 2.0
