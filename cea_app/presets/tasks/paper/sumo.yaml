# paper: the CEA paper's experiment as its authors' scripts run it. SUMO as RDQN.py in their
# repository runs it: their congested intersection (the project's geometry and demand generator
# with their vehicles, lanes and 100 s program), sumo-rl's observation and diff-waiting-time
# reward, one demand, and every episode replays the scenario of the run's seed. The agent's
# settings are in presets/algos/ under paper; docs/paper_protocol.md lists each and the defects it
# keeps.
# A ROS 2 parameters file too: cea-bridge --ros-args --params-file paper/sumo.yaml
bridge:
  ros__parameters:
    env: sumo
    scenario: paper
    observation: default
    reward: diff-waiting-time
    action_mask: false
    detection_m: 150.0
    demand_per_episode: false
    episode_seeds: fixed
