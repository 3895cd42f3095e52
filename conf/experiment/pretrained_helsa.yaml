# @package _global_
# The shipped full HELSA checkpoint: `+experiment=upper_route` (the IQL upper level trained alone,
# 20 minutes, above the shipped `pretrained_route` controller, frozen) with the upper level's
# decisions taken by its Q network at evaluation and no choice straight back into the region the
# agent came from (`eval_no_return`: that one becomes the shortest route's choice; not in the paper).
# Both levels learned, as the paper's HELSA; stored as the checkpoint's decision rule.
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=pretrained_helsa
# Measured with the same rule on an `upper_route` run (docs/benchmarks.md, "Upper level on a trained
# controller"): at 320x320/512 it ended the 2-region shuttles of the plain argmax.
defaults:
  - upper_route
  - _self_

name: pretrained_helsa
eval_no_return: true
