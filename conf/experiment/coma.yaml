# @package _global_
# Table III ablation: COMA, with the hierarchy, at the paper's setting.
# The same without the upper level: +experiment=coma_flat (or +experiment=coma meta_controller=goal).
#   python -m helsa_torchrl.train +experiment=coma
defaults:
  - paper
  - _self_

name: coma
model:
  comm: none
