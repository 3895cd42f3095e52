# @package _global_
# The README's main job on a 2-core CPU: train HELSA (both levels) at the paper's training scale
# (40x40, 8 agents) for four minutes (max_train_time_s caps it), then evaluate 20 cases at 40 and 80
# and print the table beside Table II.
#   python -m helsa_torchrl.train +experiment=quickstart
# No worker processes: on 2 cores a multi-process collector takes ~50 s just to start.
#
# Settings that are NOT the paper's, chosen from the measurements in docs/helsa.md ("Training on a
# CPU for minutes"): with the paper's rewards and RMSProp 1e-3 the controller collapses onto "stay"
# within the first minute. These keep it learning for the whole run; `+experiment=paper` keeps the
# paper's settings.
name: quickstart
seed: 0
total_frames: 60000
num_workers: 0
device: auto
log_interval: 1024
checkpoint_interval: 10240
max_train_time_s: 240
eval_after_train: true
eval_cases: 20
eval_scales: [40, 80]
eval_greedy: false            # sampled moves: the argmax policy deadlocks head-on (measured below)

env:
  progress_reward: 0.25       # dense shaping of the intrinsic reward (docs/env.md)
  region_progress_reward: 0.2 # dense shaping of F (docs/options.md)

algorithm:
  lower:
    optimizer: adam           # paper: RMSProp 1e-3 (collapses here)
    lr: 0.0001
    critic_lr: 0.0003
    gamma: 0.8
    actor_loss: expected      # every action's counterfactual advantage (COMALoss)
    critic_warmup_frames: 1024
    frames_per_batch: 256     # many small updates: an update costs ~40 ms whatever its size
    minibatch_size: 32
    num_epochs: 4
  upper:
    learning_starts: 256
    eps_anneal_steps: 3000    # upper-level decisions: a four-minute run makes a few thousand

model:
  own_cell_skip: true
