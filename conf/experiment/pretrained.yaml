# @package _global_
# Makes the shipped `pretrained`, the model to use: both levels learned, as the paper's HELSA. The IQL
# upper level (prioritized replay, 2-step SMDP targets) trained alone for 20 minutes at 80x80 / 32
# agents above the controller of +experiment=pretrained_controller (frozen; its moves sampled with its
# evaluation rule), warm-started towards the shortest region route by DQfD's large-margin term
# (algorithm.upper.margin_coef; not in the paper): every decision is labelled with the route's
# choices, as PIBT labels every state for the controller, and TD on F may move the Q network off them
# where that pays. At evaluation the Q network decides, except that a choice straight back into the
# region the agent came from becomes the route's (decision.no_return; not in the paper), stored as the
# checkpoint's decision rule.
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=pretrained       # above the shipped controller
# From scratch, the controller first (its run's policy file then replaces the shipped one):
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=pretrained_controller
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=pretrained lower_checkpoint=RUN/policy.pt
# Without the margin term (+experiment=upper, from random Q values and epsilon 1) no training episode
# was solved in 35 minutes (docs/benchmarks.md, "Upper level on a trained controller").
defaults:
  - pretrained_controller
  - _self_

name: pretrained
lower_checkpoint: pretrained    # the shipped model's controller (only its actor is read), frozen
total_frames: 0
meta_controller: learned
log_interval: 512               # options-env primitive steps
checkpoint_interval: 16384
max_train_time_s: 1200
eval_after_train: true
eval_cases: 20
eval_scales: [80]
decision:
  no_return: true               # a choice back into the region left becomes the route's

env:
  map_size: 80
  num_agents: 32
  max_episode_steps: 512
  region_progress_reward: 0.1   # paper: 0 (docs/options.md)

algorithm:
  imitation:
    episodes: 0                 # the controller is trained already
  upper:
    eps_start: 0.2              # the margin term, not random choices, starts the Q network
    eps_end: 0.05
    eps_anneal_steps: 10000     # decisions
    learning_starts: 500
    total_episodes: 0           # until max_train_time_s
    margin_coef: 1.0
    margin: 0.8
