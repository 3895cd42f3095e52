# @package _global_
# The pretrained_route recipe (imitation of PIBT under the shortest region route over 10x10 regions,
# 6 DAgger rounds driven with the evaluation rule, priority and intent marks) on crowded training
# episodes: 24 agents on the 40x40 map, 3x Table I's robot density, so the episodes hold more of the
# encounters (standoffs in narrow passages) that decide the large scales.
# Evaluated after training on the quickstart's 20 cases at 40x40/8 and 80x80/32 (Table I counts).
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=pretrained_crowd
defaults:
  - pretrained_route
  - _self_

name: pretrained_crowd
env:
  num_agents: 24                # Table I: 8 on 40x40; evaluation uses Table I's counts
