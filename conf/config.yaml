# HELSA: the root of the Hydra config tree (schemas: helsa_torchrl/config.py, `base_config`).
#   python -m helsa_torchrl.train +experiment=quickstart            # one run
#   python -m helsa_torchrl.train +experiment=smoke env.fov=9        # any field can be overridden
#   python -m helsa_torchrl.evaluate checkpoint=runs/.../last.pt     # evaluation
# Unknown keys and wrong types fail while composing; ranges are checked by config.validate().
defaults:
  - base_config
  - env: default
  - algorithm: helsa
  - model: default
  - _self_

name: default
seed: 0
total_frames: 1000000
hierarchy: true
meta_controller: learned
num_workers: 0          # collection processes (local backend) or collector workers (multiprocess, ray)
num_envs: 1             # instances per collector env; > 1: one BatchedMAPFEnv (the env's own subgoal route)
collector:
  backend: local        # local | multiprocess | ray (docs/training.md: Faster collection)
  ray_address: null     # ray: null starts a local Ray instance; auto or host:port joins a running one
  ray_num_cpus: null    # the local Ray instance's CPUs (null: all of them)
device: auto
logger: csv
log_interval: 1000
checkpoint_interval: 50000
max_train_time_s: null
resume: null
lower_checkpoint: null  # a trained controller (its actor), frozen: only the upper level trains
checkpoint: null
eval_after_train: false
eval_cases: 100
eval_scales: [40, 80, 160, 240, 320, 400]
eval_seed: 1000000
eval_workers: 1
eval_greedy: true
eval_temperature: 1.0        # eval_greedy=false: sampled moves from logits / temperature
eval_occupied_penalty: 0.0   # >0: lowers the logits of moves into cells the agent sees occupied
eval_no_return: false        # learned upper level: a choice back into the region left becomes the route's
shield: null            # evaluate/reproduce: pibt resolves the learned moves into conflict-free ones
suite: null             # evaluate: a benchmark suite (dense: POGEMA's protocol) instead of Table I
instances: null         # evaluate/reproduce: a folder of MovingAI .map/.scen files instead of Table I
instances_agents: null  # the first k agents of each .scen (null: all)
out_dir: null  # null: the Hydra run folder below

hydra:
  job:
    chdir: false  # version_base 1.3 keeps the working directory; runs read their folder from HydraConfig
    config:
      override_dirname:
        exclude_keys: [experiment]
  run:
    dir: runs/${name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: runs/${name}/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
