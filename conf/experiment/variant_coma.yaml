# @package _global_
# Makes the shipped `variant_coma`, Table III's variant "COMA": the recipe of `pretrained`'s controller
# (+experiment=pretrained_controller: imitation of PIBT under the shortest region route over 10x10
# regions, 6 DAgger rounds driven with the evaluation rule, priority and intent marks) with communication and attention off.
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=variant_coma
# Table III (python -m helsa_torchrl.reproduce table3) runs it with the hierarchy (its own route) and
# without (the whole map one region), as the paper evaluates its variants trained with the hierarchy;
# the third variant, COMA+Comm+Attention, is `pretrained`'s own controller under the same route.
defaults:
  - pretrained_controller
  - _self_

name: variant_coma
model:
  comm: none
