# DDPG (ddpg, ddpg-per, ddpg-cea, ddpg-cea-per): the settings per task preset, on top of the
# defaults (cea_ros/core/config.py DDPGConfig, the paper's table). `cea` applies to the -cea algos.
# An entry NAME/ENV adds to NAME's for that env.
# paper: DDPG and its CEA as the CEA authors' DDPG.py runs them (docs/paper_protocol.md)
paper:
  truncation_is_terminal: true   # their target: 1 - dones | truncated (a defect, kept)
  cea:
    interval_episodes: 20        # a round after episodes 0, 20, 40, ... while the buffer is not full
    rows_per_round: 128          # 128 unused rows drawn at random
    threshold_ratio: 0.2         # their distance ratio
    expand_empty_slots: true     # their rows are drawn from the first size - 1 slots, empty ones too
    entropy_init: grid           # new actions start on an even grid, 3 values per dimension
    entropy_normalize: true      # their KDE is normalised on the box before its entropy
paper/pendulum:
  cea:
    n_new_actions: 3             # their script stops at its first round here (docs/paper_protocol.md)
    sta_file: paper-pendulum.pt
paper/lunar:
  cea:
    n_new_actions: 9             # 3 x 3 on the 2-D box
    cf_action_index: true        # they store argmax(action) in place of the action (a defect, kept)
    sta_file: paper-lunar.pt
