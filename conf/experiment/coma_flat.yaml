# @package _global_
# Table III ablation: COMA without hierarchy: no upper level; the controller alone, with its goal
# vertex as the subgoal everywhere (the whole map is one region; env.region_size is ignored).
#   python -m helsa_torchrl.train +experiment=coma_flat
defaults:
  - coma
  - _self_

name: coma_flat
meta_controller: goal
