# Rainbow DQN (rdqn, rdqn-per, rdqn-cea, rdqn-cea-per): the settings per task preset, on top of
# the defaults (cea_ros/core/config.py RainbowConfig). `cea` applies to the -cea algos. An entry
# NAME/ENV adds to NAME's for that env. Measured in docs/results.md; a task not listed here runs
# the defaults.
sumo-rl: {}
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
# paper: Rainbow as the CEA authors' scripts run it (docs/paper_protocol.md), defects included
paper:
  n_step: 1                      # their DQNAgent(..., n_step=1)
  warmup: 256                    # they learn once the buffer holds 2 x batch_size rows
  beta_anneal_steps: 150         # their PER beta reaches ~1 about 150 updates in (an approximation)
  truncation_is_terminal: true   # done = terminated or truncated (a defect, kept)
  prob_floor: 0.001              # their dist.clamp(min=1e-3) before the log: no gradient below it (a defect, kept)
  projection_drops_exact: true   # their C51 projection loses an atom that lands exactly on an atom (a defect, kept)
  per_weights_batch_mean: true   # their (B, 1) x (B,) broadcast: mean(weights) x mean(loss) (a defect, kept)
  cea:
    interval_steps: 256          # a round every 2 x batch_size steps while the buffer is not full
    rows_per_round: 0            # every real row not used before (their batch_size argument is unused)
    cf_done: zero                # counterfactual rows are stored with done = 0
    expand_empty_slots: true     # their buffer takes its empty slots for real rows (a defect, kept)
paper/highway:
  cea:
    threshold_ratio: 0.2         # highway_RDQN.py passes distance_threshold=0.2
    sta_file: paper-highway.pt   # pre-trained on random-policy data; a bare name is in the STA cache
paper/sumo:
  cea:
    sta_file: paper-sumo.pt      # RDQN.py keeps distance_threshold 0.1 (the default)
