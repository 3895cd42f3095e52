# Network sizes (schema and defaults: helsa_torchrl/config.py, ModelSchema), sized for a 2-core CPU:
# 16 channels x 2 blocks ~ 1.4 MMAC per agent. The paper gives no channel counts. GPU runs: model=large.
defaults:
  - base_model
  - _self_
