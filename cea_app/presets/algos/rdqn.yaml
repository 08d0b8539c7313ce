# Rainbow DQN (rdqn, rdqn-per, rdqn-cea, rdqn-cea-per): the settings tuned per task preset, on top
# of the paper's defaults (cea_ros/core/config.py RainbowConfig). `cea` applies to the -cea algos.
# Measured in docs/results.md; a task not listed here runs the defaults.
paper: {}
traffic:
  gamma: 0.95    # a horizon of about 100 s instead of 500 s
  v_min: -30.0   # the C51 support of discounted halting returns at gamma 0.95
  v_max: 0.0
  cea:
    sta: {condition_on_state: true, standardize: true, set_action_determined: true}
congested:
  gamma: 0.95
  v_min: -100.0
  v_max: 0.0
  cea:
    sta: {condition_on_state: true, standardize: true, set_action_determined: true}
