# @package _global_
# The README's main job on a 2-core CPU, end to end in about 15 minutes: imitation of PIBT (the
# lower level's warm start), COMA fine-tuning from it, then 20 evaluation cases at 40x40/8 and
# 80x80/32 (fresh seeds), printed beside Table II.
#   python -m helsa_torchrl.train +experiment=quickstart
# No worker processes: on 2 cores a multi-process collector takes ~50 s just to start.
#
# Departures from the paper (docs/helsa.md, "Imitation warm start and fine-tuning"), all chosen from
# measurements: the controller starts from behaviour cloning of PIBT (with DAgger rounds); the
# subgoals come from the env's shortest region route (the upper level is not trained here: a few
# minutes of IQL do not beat the route); collisions cost only the agents involved -0.5 each
# (reward_mode=individual) instead of -5 for the whole team, so "stay" is not the optimal move;
# Adam with a ramped actor lr and a decaying KL term toward the warm-start policy; moves are
# sampled at evaluation (the argmax policy deadlocks head-on). `+experiment=paper` keeps the paper's.
name: quickstart
seed: 0
total_frames: 8192
hierarchy: true
meta_controller: shortest_route
num_workers: 0
device: auto
log_interval: 256
checkpoint_interval: 0
max_train_time_s: 720           # whole training (imitation included); evaluation comes after
eval_after_train: true
eval_cases: 20
eval_scales: [40, 80]
eval_seed: 1000000              # case k uses eval_seed + k; training episodes use other seeds
eval_greedy: false              # sampled moves (documented above)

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
    dagger_rounds: 2
    dagger_episodes: 60
    dagger_epochs: 1
    kl_coef: 1.0
    kl_decay_frames: 8192
    actor_lr_ramp_frames: 4096
  lower:
    optimizer: adam             # paper: RMSProp 1e-3
    lr: 0.00005
    critic_lr: 0.0003
    gamma: 0.8
    actor_loss: expected        # every action's counterfactual advantage (COMALoss)
    critic_warmup_frames: 1024
    frames_per_batch: 256
    minibatch_size: 64
    num_epochs: 2

model:
  own_cell_skip: true
