# @package _global_
# Sec. IV-E / Fig. 5, partitioning granularity: one training run per region size.
#   python -m helsa_torchrl.train -m +experiment=region_sweep                  # sizes from hydra.sweeper.params
#   python -m helsa_torchrl.train -m +experiment=region_sweep env.region_size=6,8,10,12,14
# Runs land in runs/region_sweep/multirun/<time>/<job>_env.region_size=<r>/. The sweep is at the paper's
# setting; shrink it for a try, e.g. total_frames=200000.
# The paper's own study trains once at 10 and varies the region size at test time:
#   python -m helsa_torchrl.evaluate -m checkpoint=PATH env.region_size=6,8,10,12,14
#
# Launchers (the default, basic, runs the jobs one after another in this process):
# - Local parallel jobs: `pip install hydra-joblib-launcher`, then add
#     hydra/launcher=joblib hydra.launcher.n_jobs=2
#   Each job collects in its own process (paper's batched env, no worker processes): keep n_jobs within
#   the cores (on a 2-core machine: n_jobs=2).
# - SLURM: `pip install hydra-submitit-launcher`, then add
#     hydra/launcher=submitit_slurm hydra.launcher.partition=PART hydra.launcher.timeout_min=1440
#     hydra.launcher.gpus_per_node=1 hydra.launcher.cpus_per_task=8 hydra.launcher.mem_gb=32
#   (submitit_local runs the same jobs on this machine, for a dry run). List every launcher field
#   with: python -m helsa_torchrl.train hydra/launcher=submitit_slurm --cfg hydra -p hydra.launcher
defaults:
  - paper
  - _self_

name: region_sweep

hydra:
  sweeper:
    params:
      env.region_size: 6,8,10,12,14
