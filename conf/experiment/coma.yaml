# @package _global_
# Table III ablation: COMA, with the hierarchy, at the paper's setting.
# The same without the upper level: +experiment=coma_flat (or +experiment=coma hierarchy=false).
#   python -m helsa_torchrl.train +experiment=coma
defaults:
  - paper
  - _self_

name: coma
hierarchy: true
model:
  comm: none
