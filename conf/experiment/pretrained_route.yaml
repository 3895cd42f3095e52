# @package _global_
# The pretrained recipe (+experiment=pretrained: imitation of PIBT with the priority and intent
# marks, COMA fine-tuning off) imitated under the hierarchy: the env's shortest region route over
# 10x10 regions sets every subgoal, in PIBT's demonstrations, the DAgger rounds and the evaluation
# after training (meta_controller=shortest_route: a rule-based upper level; no upper level is trained).
# 6 DAgger rounds (the quickstart's), ~10 minutes on one core.
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=pretrained_route
# Measured (docs/results.md, "Under the hierarchy at 240-400"): under the route it solves the
# 400x400/800 cases the flat-trained checkpoint fails there.
defaults:
  - pretrained
  - _self_

name: pretrained_route
hierarchy: true
meta_controller: shortest_route
algorithm:
  imitation:
    dagger_rounds: 6
