# @package _global_
# The pretrained_route recipe (imitation of PIBT under the shortest region route over 10x10 regions,
# 6 DAgger rounds driven with the evaluation rule, priority and intent marks) on crowded training
# episodes: 24 agents on the 40x40 map (3x Table I's robot density) and, in every imitation episode,
# 2 agent pairs planted as dead-end swaps (algorithm.imitation.dead_end_swaps; one agent starts at
# the closed end of a dead-end corridor, the other's goal is there), the situation behind the
# unsolved 240x240/288 cases of pretrained_route, which random 40x40/8 maps seldom produce.
# Evaluated after training on the quickstart's 20 cases at 40x40/8 and 80x80/32 (Table I counts).
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=pretrained_dense
defaults:
  - pretrained_route
  - _self_

name: pretrained_dense
env:
  num_agents: 24                # Table I: 8 on 40x40; evaluation uses Table I's counts
algorithm:
  imitation:
    dead_end_swaps: 2
