# @package _global_
# Table III ablation: COMA+Comm+Attention (HELSA's lower level), with the hierarchy, at the paper's setting.
# The same without the upper level: +experiment=coma_comm_attention_flat (or +experiment=coma_comm_attention meta_controller=goal).
#   python -m helsa_torchrl.train +experiment=coma_comm_attention
defaults:
  - paper
  - _self_

name: coma_comm_attention
model:
  comm: attention
