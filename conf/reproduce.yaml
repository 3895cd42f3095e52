# `python -m helsa_torchrl.reproduce table2|table3|fig5 [overrides]` (schema: helsa_torchrl/reproduce.py,
# ReproduceConfig; the fields and their defaults are documented there and in docs/reproduction.md).
#   python -m helsa_torchrl.reproduce table2 checkpoint=PATH cases=20 workers=2
defaults:
  - base_reproduce
  - _self_

hydra:
  job:
    chdir: false
  run:
    dir: runs/reproduce/${table}/hydra/${now:%Y-%m-%d_%H-%M-%S}
