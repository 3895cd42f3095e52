# @package _global_
# The pretrained recipe (+experiment=pretrained: imitation of PIBT with the priority and intent
# marks, COMA fine-tuning off) imitated under the hierarchy: the env's shortest region route over
# 10x10 regions sets every subgoal, in PIBT's demonstrations, the DAgger rounds and the evaluation
# after training (meta_controller=shortest_route: a rule-based upper level; no upper level is trained).
# 6 DAgger rounds (the quickstart's) driven with the evaluation rule (dagger_driver: eval: sampled
# moves with the occupied penalty 6, so DAgger labels the states the evaluated policy visits),
# ~10 minutes on one core.
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=pretrained_route
# Measured (docs/results.md, Table II): under the route it solves the 400x400/800 cases the
# flat-trained checkpoint fails there; driving DAgger with the evaluation rule instead of plain
# sampling gave SR 0.80 / 1.00 / 1.00 at 240 / 320 / 400 (5 cases each) against 0.80 / 0.80 / 1.00.
defaults:
  - pretrained
  - _self_

name: pretrained_route
hierarchy: true
meta_controller: shortest_route
algorithm:
  imitation:
    dagger_rounds: 6
    dagger_driver: eval
