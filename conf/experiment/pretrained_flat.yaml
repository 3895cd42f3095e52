# @package _global_
# Makes the shipped `pretrained_flat`: the controller trained and run flat (the whole map one region;
# Table III's "w/o hierarchy" model, the choice on small maps). The quickstart's imitation of PIBT
# (behaviour cloning then DAgger rounds, priority and intent marks, COMA fine-tuning off) with 10
# DAgger rounds instead of 6, then the quickstart's 20 evaluation cases at 40x40/8 and 80x80/32
# (fresh seeds) with the quickstart's decoding (sampled, occupied penalty 6).
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=pretrained_flat
# The budget is set by episodes and rounds (reproducible for a fixed seed and thread count);
# max_train_time_s is only a safety cap (no DAgger round starts after it).
# The departure from the quickstart, from its measurements (docs/experiments.md, "Learning"): more DAgger
# rounds helped most there (1 -> 3 -> 5 rounds: CA 497 -> 481 -> 83 per case at 80x80/32, before the
# marks). As there, the COMA critic is not pretrained (critic: false; it costs ~2x a BC update and
# only COMA fine-tuning, off here, reads it). Flat: a controller trained on 40x40/8 keeps the agent
# density of every Table I scale; `helsa_torchrl.evaluate ... meta_controller=shortest_route` runs it
# under the hierarchy.
name: pretrained_flat
seed: 0
total_frames: 0                 # no COMA fine-tuning (docs/experiments.md)
meta_controller: goal
num_workers: 0
device: auto
log_interval: 256
checkpoint_interval: 0
max_train_time_s: 3000          # safety cap only
eval_after_train: true
eval_cases: 20
eval_scales: [40, 80]
eval_seed: 1000000              # case k uses eval_seed + k; training episodes use other seeds
decision:
  greedy: false                 # sampled moves
  occupied_penalty: 6           # the quickstart's decoding (conf/experiment/quickstart.yaml)

env:
  reward_mode: individual       # paper: team
  collision_penalty: -0.5       # paper: -5, paid by the whole team
  progress_reward: 0.1          # dense shaping of the intrinsic reward (docs/env.md)

algorithm:
  imitation:
    episodes: 300
    expert: pibt
    epochs: 2
    batch_size: 256
    slice_len: 16
    lr: 0.001
    critic: false
    dagger_rounds: 10
    dagger_episodes: 60
    dagger_epochs: 1

model:
  own_cell_skip: true
  priority_marks: true          # paper: the agents channel shows presence only
  intent_marks: true
