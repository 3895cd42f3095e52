# HELSA: COMA at the lower level, IQL at the upper level (paper IV-B where it says; the rest are
# choices the paper leaves open: marked "not in the paper").
defaults:
  - base_algorithm
  - _self_

name: helsa
lower:                      # COMA actor-critic over primitive moves
  optimizer: rmsprop        # paper: RMSProp for actor and critic
  lr: 0.001                 # paper
  critic_lr: 0.001          # paper
  rmsprop_alpha: 0.99       # paper ("decay rate")
  rmsprop_eps: 1.0e-05      # not in the paper
  gamma: 0.99               # not in the paper for the lower level
  td_lambda: 0.8            # not in the paper
  entropy_coef: 0.01        # not in the paper
  actor_loss: sampled       # COMA's -A log pi(a) (paper); expected: every action's A, weighted by pi
  critic_loss: l2
  target_update: hard       # hard: copy every target_update_interval critic updates; soft: Polyak tau
  tau: 0.005
  target_update_interval: 200
  frames_per_batch: 1024    # 4 episodes of 256 steps
  minibatch_size: 1024
  num_epochs: 1
  max_grad_norm: 10.0
  critic_warmup_frames: 0   # frames of critic-only updates before the actor learns (not in the paper)
upper:                      # IQL meta controller over region subgoals, prioritized replay
  optimizer: adam           # not in the paper
  lr: 0.0005                # not in the paper
  rmsprop_alpha: 0.99
  batch_size: 32            # paper
  n_steps: 2                # paper: 2-step TD (Eq. 4)
  gamma: 0.99               # paper
  buffer_size: 100000
  learning_starts: 1000
  per_alpha: 0.6
  per_beta: 0.4
  eps_start: 1.0
  eps_end: 0.05
  eps_anneal_steps: 50000   # upper-level decisions
  target_update_interval: 200
  double_dqn: true
  max_grad_norm: 10.0
  episodes_per_iteration: 1  # options-env episodes per iteration (not in the paper)
  num_envs: 1                # of those, played at once as one BatchedOptionsEnv (must divide them)
  total_episodes: 0          # upper-only runs (lower_checkpoint): options-env episodes; 0 = until max_train_time_s
imitation:                  # warm start of the lower level by imitation + DAgger (not in the paper)
  episodes: 0               # teacher-driven episodes; 0 = no imitation phase
  expert: pibt              # the teacher: pibt | lacam | greedy
  teacher_time_limit: 5.0   # seconds per LaCAM plan (expert = lacam); no plan: the state is not learned
  epochs: 2.0
  batch_size: 256           # frames per minibatch
  slice_len: 16             # consecutive steps per slice (the critic's TD(lambda) horizon)
  lr: 0.001
  critic: true              # pretrain the COMA critic on the same slices
  critic_every: 1
  buffer_size: 100000       # frames, per agent count
  dagger_rounds: 0
  dagger_episodes: 50
  dagger_epochs: 1.0
  dagger_driver: sampled    # sampled | eval
  dead_end_swaps: 0
  mix: []                   # items {family, map_size (optional), num_agents}, round robin; []: the env's maps
  kl_coef: 0.0
  kl_decay_frames: 0
  actor_lr_ramp_frames: 0
