# Sized for a 2-core CPU (16 channels x 2 blocks ~ 1.4 MMAC per agent;
# measured: the whole lower actor ~24-36 ms per step for 800 agents, see docs/benchmarks.md). The paper
# gives no channel counts. GPU runs: model=large.
defaults:
  - base_model
  - _self_

encoder_channels: 16
encoder_blocks: 2
encoder_hidden: 128
comm: true                # Table III ablations: COMA (comm/attention off), COMA+Comm, COMA+Comm+Attention
attention: true
comm_radius: null         # null: fov // 2 (the field of view)
max_neighbors: 8
gumbel_tau: 1.0
comm_merge: concat
own_cell_skip: false       # skip from the agent's own cell past the CNN (not in the paper)
priority_marks: false      # agents channel: 2 = a neighbour with a higher PIBT priority (not in the paper)
intent_marks: false        # with priority_marks: higher-priority neighbours drawn where they intend to go
critic_hidden: 128
upper_encoder_channels: 16
upper_encoder_blocks: 1
upper_encoder_hidden: 128
dueling_hidden: 128
