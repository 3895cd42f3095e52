# HELSA: COMA at the lower level, IQL at the upper level, an optional imitation warm start. Every
# field and its default lives in the schema (helsa_torchrl/config.py: AlgorithmSchema, with the
# paper's values marked "paper" and the choices it leaves open "not in the paper"); print the
# composed values with `python -m helsa_torchrl.train --cfg job`.
defaults:
  - base_algorithm
  - _self_
