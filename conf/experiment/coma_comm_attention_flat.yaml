# @package _global_
# Table III ablation: COMA+Comm+Attention (HELSA's lower level) without hierarchy: no upper level; the controller alone, with its goal
# vertex as the subgoal everywhere (the whole map is one region; env.region_size is ignored).
#   python -m helsa_torchrl.train +experiment=coma_comm_attention_flat
defaults:
  - coma_comm_attention
  - _self_

name: coma_comm_attention_flat
meta_controller: goal
