# @package _global_
# The README's main job on a 2-core CPU, end to end in about 15 minutes: imitation of PIBT (the
# lower level's warm start), COMA fine-tuning from it, then 20 evaluation cases at 40x40/8 and
# 80x80/32 (fresh seeds), printed beside Table II.
#   python -m helsa_torchrl.train +experiment=quickstart
# No worker processes: on 2 cores a multi-process collector takes ~50 s just to start.
#
# Departures from the paper (docs/helsa.md, section 7), all chosen from measurements:
# - the controller starts from behaviour cloning of PIBT, with a DAgger round (PIBT labels the
#   states the sampling actor visits); COMA then fine-tunes it;
# - flat (hierarchy=false, Table III's "w/o hierarchy": every subgoal is the goal vertex, no upper
#   level): imitation under the region route reached SR 0.70 at 80x80/32 where flat reached 0.90;
# - collisions cost only the agents involved, -0.5 each (reward_mode=individual), instead of -5 for
#   the whole team, so "stay" is not the optimal move;
# - Adam, the actor's lr ramped from 0 after a critic-only warm-up, a KL term toward the warm-start
#   policy that decays to 0;
# - moves are sampled from the policy at evaluation (temperature 1): argmax, or temperatures 0.5 and
#   0.25, deadlock (SR 0.40-0.50 at 40x40/8, 0.00 at 80x80/32).
# `+experiment=paper` keeps the paper's settings.
name: quickstart
seed: 0
total_frames: 8192
hierarchy: false
num_workers: 0
device: auto
log_interval: 256
checkpoint_interval: 0
max_train_time_s: 540           # whole training (imitation included); evaluation comes after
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
    episodes: 250
    expert: pibt
    epochs: 2
    batch_size: 256
    slice_len: 16
    lr: 0.001
    critic_every: 4             # the critic learns on every 4th minibatch (it costs ~2x BC)
    dagger_rounds: 1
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
