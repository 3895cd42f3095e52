# @package _global_
# CI smoke run, under a minute on a 2-core CPU: a 16x16 map with 4 agents, a few hundred frames,
# tiny networks (every module on: comm + attention + the learned upper level), no worker processes,
# then a 2-case evaluation at 40x40 / 8 agents.
#   python -m helsa_torchrl.train +experiment=smoke
name: smoke
seed: 0
total_frames: 384
num_workers: 0
device: cpu
log_interval: 64
checkpoint_interval: 192
max_train_time_s: 50
eval_after_train: true
eval_cases: 2
eval_scales: [40]

env:
  map_size: 16
  num_agents: 4
  region_size: 8
  max_episode_steps: 64

algorithm:
  lower:
    frames_per_batch: 64
    minibatch_size: 64
    target_update_interval: 4
  upper:
    batch_size: 8
    buffer_size: 512
    learning_starts: 16
    eps_anneal_steps: 100
    target_update_interval: 10

model:
  encoder_channels: 8
  encoder_blocks: 1
  encoder_hidden: 32
  max_neighbors: 3
  critic_hidden: 32
  upper_encoder_channels: 8
  upper_encoder_hidden: 32
  dueling_hidden: 32
