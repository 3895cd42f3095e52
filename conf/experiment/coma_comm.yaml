# @package _global_
# Table III ablation: COMA+Comm, with the hierarchy, at the paper's setting.
# The same without the upper level: +experiment=coma_comm_flat (or +experiment=coma_comm meta_controller=goal).
#   python -m helsa_torchrl.train +experiment=coma_comm
defaults:
  - paper
  - _self_

name: coma_comm
model:
  comm: mean
