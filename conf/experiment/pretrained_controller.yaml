# @package _global_
# Makes the controller of the shipped `pretrained` (its lower level; the first step of its recipe):
# the pretrained_flat recipe (+experiment=pretrained_flat: imitation of PIBT with the priority and
# intent marks, COMA fine-tuning off) imitated under the hierarchy: the env's shortest region route
# over 10x10 regions sets every subgoal, in PIBT's demonstrations, the DAgger rounds and the evaluation
# after training (meta_controller=shortest_route: a rule-based upper level; no upper level is trained).
# 6 DAgger rounds (the quickstart's) driven with the evaluation rule (dagger_driver: eval: sampled
# moves with the occupied penalty 6, so DAgger labels the states the evaluated policy visits),
# ~10 minutes on one core.
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=pretrained_controller
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=pretrained lower_checkpoint=RUN/policy.pt
# The shipped controller runs alone under the route with
#   python -m helsa_torchrl.evaluate checkpoint=pretrained meta_controller=shortest_route
defaults:
  - pretrained_flat
  - _self_

name: pretrained_controller
meta_controller: shortest_route
algorithm:
  imitation:
    dagger_rounds: 6
    dagger_driver: eval
