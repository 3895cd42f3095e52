# @package _global_
# The README's main job on a 2-core CPU, in 6-11 minutes end to end: imitation of PIBT (the
# lower level's behaviour cloning, then DAgger rounds, as many of the 6 as start within
# max_train_time_s), then 20 evaluation cases at 40x40/8 and 80x80/32 (fresh seeds), printed beside
# Table II. Measured (README, docs/experiments.md): a fresh clone, all 6 DAgger rounds, 7 min 34 s
# to train and evaluate after a 2.5-minute install: SR 1.00 / 1.00, CA 0.00 / 2.00 per case.
#   python -m helsa_torchrl.train +experiment=quickstart
#   python -m helsa_torchrl.train +experiment=quickstart total_frames=8192 algorithm.imitation.critic=true \
#       model.priority_marks=false model.intent_marks=false   # + COMA fine-tuning (no marks there)
# COMA fine-tuning is off here (total_frames: 0) because it made the policy worse in every run
# measured (docs/experiments.md, "Learning": SR 0.95 -> 0.40 at 40x40/8 after 8192 frames); the settings
# below are the ones measured, for `total_frames > 0`.
# No worker processes: on 2 cores a multi-process collector takes ~50 s just to start.
#
# Departures from the paper (docs/reproduction.md), all chosen from measurements (docs/experiments.md):
# - the controller is behaviour cloning of PIBT, with DAgger rounds (PIBT labels the states the
#   sampling actor visits);
# - flat (meta_controller=goal, Table III's "w/o hierarchy": every subgoal is the goal vertex, no upper
#   level): imitation under the region route reached SR 0.70 at 80x80/32 where flat reached 0.90;
# - collisions cost only the agents involved, -0.5 each (reward_mode=individual), instead of -5 for
#   the whole team, so "stay" is not the optimal move (the critic learns these rewards);
# - fine-tuning (when on): Adam, the actor's lr ramped from 0 after a critic-only warm-up, a KL term
#   toward the warm-start policy that decays to 0;
# - each agent sees which neighbours have a higher PIBT priority and where those intend to go (the
#   agents channel marked by `model.priority_marks` / `model.intent_marks`: each agent tells its FoV
#   neighbours its priority and its first-choice move; docs/experiments.md, "Learning":
#   CA 30.1 -> 19.2 per case at 80x80/32 over 40 cases, paths shorter);
# - moves are sampled from the policy at evaluation: argmax, or temperatures 0.5 and 0.25, deadlock
#   (SR 0.40-0.50 at 40x40/8, 0.00 at 80x80/32); the logits of moves into cells the agent sees
#   occupied now or a higher-priority neighbour claims are lowered by 6 (the agent's own observation
#   and its neighbours' messages, not a shield; fresh seeds, 30 cases: CA 14.30 -> 1.10 at 80x80/32,
#   AS/LB 1.06 -> 1.06; docs/experiments.md, "Decoding rules").
# `+experiment=paper` keeps the paper's settings.
name: quickstart
seed: 0
total_frames: 0                 # COMA fine-tuning frames after imitation (see above)
meta_controller: goal
num_workers: 0
device: auto
log_interval: 256
checkpoint_interval: 0
max_train_time_s: 600           # whole training (imitation included); evaluation comes after
eval_after_train: true
eval_cases: 20
eval_scales: [40, 80]
eval_seed: 1000000              # case k uses eval_seed + k; training episodes use other seeds
decision:
  greedy: false                 # sampled moves (documented above)
  occupied_penalty: 6           # moves into cells the agent sees occupied or a higher-priority
                                # neighbour claims lowered (docs/experiments.md)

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
    critic: false               # only COMA fine-tuning (off) reads the critic: not pretrained here
    critic_every: 4             # with critic=true: on every 4th minibatch (it costs ~2x BC)
    dagger_rounds: 6             # none starts after max_train_time_s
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
  priority_marks: true          # paper: the agents channel shows presence only
  intent_marks: true
