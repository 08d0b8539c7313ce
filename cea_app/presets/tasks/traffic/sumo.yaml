# traffic: the recommended SUMO task. The traffic observation (time in phase; queue, approaching
# vehicles and wait per lane within 300 m), the action mask, the halting reward, a 20 s minimum
# phase and, on the project's intersection, new demand every episode (drawn from its seed).
# A ROS 2 parameters file too: cea-bridge --ros-args --params-file traffic/sumo.yaml
bridge:
  ros__parameters:
    env: sumo
    observation: traffic
    action_mask: true
    reward: halting
    min_phase: 20
    detection_m: 300.0
    demand_per_episode: true
