# @package _global_
# The paper's setting (IV-B): train at 40x40 / 8 agents / density 0.2, FoV 11, 10x10 regions, 256
# steps; lower level COMA with RMSProp lr 1e-3 alpha 0.99; upper level IQL with batch 32, gamma 0.99,
# 2-step TD; evaluate 100 cases at every Table I scale. The paper does not give the training length
# or the network sizes: total_frames is our choice, and on a GPU add `model=large`. Collection steps
# one BatchedMAPFEnv of num_envs instances in the training process (no worker processes), each batch
# one whole episode of every instance; another B needs frames_per_batch = B x 256 to keep that.
#   python -m helsa_torchrl.train +experiment=paper
name: paper
seed: 0
total_frames: 10000000
meta_controller: learned
num_workers: 0
num_envs: 32            # one BatchedMAPFEnv of 32 instances (benchmarks/train_throughput.py: the fastest B)
device: auto
log_interval: 10240
checkpoint_interval: 200000
eval_after_train: true
eval_cases: 100
eval_scales: [40, 80, 160, 240, 320, 400]

env:
  map_size: 40
  num_agents: 8
  obstacle_density: 0.2
  fov: 11
  region_size: 10
  max_episode_steps: 256

algorithm:
  lower:
    frames_per_batch: 8192      # num_envs x max_episode_steps: one whole episode of every instance
    optimizer: rmsprop
    lr: 0.001
    critic_lr: 0.001
    rmsprop_alpha: 0.99
  upper:
    episodes_per_iteration: 8   # one options episode per 1,024 frames, as with the 1,024-frame batches before
    num_envs: 8                 # played at once as one BatchedOptionsEnv
    batch_size: 32
    n_steps: 2
    gamma: 0.99
