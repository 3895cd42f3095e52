# @package _global_
# Table III variant "COMA" imitated under the hierarchy: the pretrained_route recipe
# (+experiment=pretrained_route: imitation of PIBT under the shortest region route over 10x10 regions,
# 6 DAgger rounds driven with the evaluation rule, priority and intent marks) with communication and attention off.
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=pretrained_route_coma
# Table III (python -m helsa_torchrl.reproduce table3) runs it with the hierarchy (its own route) and
# without (the whole map one region), as the paper evaluates its variants trained with the hierarchy.
defaults:
  - pretrained_route
  - _self_

name: pretrained_route_coma
model:
  comm: false
  attention: false
