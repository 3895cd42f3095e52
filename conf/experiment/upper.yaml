# @package _global_
# The upper level (IQL meta controller, prioritized replay, 2-step SMDP targets) trained alone on top
# of a trained, frozen controller at 80x80 / 32 agents (the largest Table I scale where a 2-core CPU
# sees tens of episodes in 25 minutes: one gradient step per decision, Algorithm 1), then compared
# with the built-in meta controllers above the same controller at 160 to 400:
#   python -m helsa_torchrl.train +experiment=quickstart        # the controller: RUN/imitation.pt
#   python -m helsa_torchrl.train +experiment=upper lower_checkpoint=RUN/imitation.pt
#   python benchmarks/upper_level_eval.py runs/upper/.../last.pt
# The controller's actor loads from `lower_checkpoint` (the model section must be its own: the
# quickstart's, below) and stays frozen: no COMA, no primitive collection (total_frames 0); its moves
# are sampled, as the quickstart evaluates it. Logs and checkpoints count the options env's
# primitive steps. Departure from the paper: `region_progress_reward` shapes F (docs/options.md),
# so that minutes of training see more than the rare arrivals.
name: upper
seed: 0
lower_checkpoint: null          # required: lower_checkpoint=PATH (a trained controller)
total_frames: 0
meta_controller: learned
num_workers: 0
device: auto
log_interval: 512               # options-env primitive steps (one 80x80 episode)
checkpoint_interval: 16384
max_train_time_s: 1500
eval_after_train: false         # benchmarks/upper_level_eval.py compares the meta controllers
eval_cases: 5
eval_scales: [160, 240, 320, 400]
eval_seed: 1000000
decision:
  greedy: false                 # sampled moves, as the controller was evaluated

env:
  map_size: 80
  num_agents: 32
  max_episode_steps: 512
  reward_mode: individual       # the controller's training env (the options env pays F only)
  collision_penalty: -0.5
  progress_reward: 0.1
  region_progress_reward: 0.1   # paper: 0

algorithm:
  upper:
    eps_start: 1.0
    eps_end: 0.05
    eps_anneal_steps: 20000     # decisions (about 40 % of a 25-minute run)
    learning_starts: 1000
    total_episodes: 0           # until max_train_time_s

model:
  own_cell_skip: true
