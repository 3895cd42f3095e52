# @package _global_
# Table III variant "COMA + Comm" of the shipped checkpoints: the pretrained recipe (+experiment=pretrained:
# flat imitation of PIBT on 40x40/8, priority and intent marks) with attention off, and 6 DAgger rounds (the quickstart's)
# instead of 10 so that it fits ~20 minutes on 2 shared cores.
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=pretrained_coma_comm
# Departure from the paper: Table III trains each variant with the hierarchy; this one is trained flat
# and evaluated with the hierarchy (meta_controller=shortest_route) and without.
defaults:
  - pretrained
  - _self_

name: pretrained_coma_comm
algorithm:
  imitation:
    dagger_rounds: 6
model:
  comm: true
  attention: false
