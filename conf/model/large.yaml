# For a GPU: 64 channels x 2 blocks is ~18 MMAC per agent (~200 ms per step for 800 agents on 2 CPU
# cores). Use with `model=large`.
defaults:
  - default
  - _self_

encoder_channels: 64
encoder_hidden: 256
critic_hidden: 256
upper_encoder_channels: 32
upper_encoder_hidden: 256
dueling_hidden: 256
