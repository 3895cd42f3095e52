# @package _global_
# The README's main job on a 2-core CPU: train HELSA at the paper's training scale (40x40, 8 agents)
# for a few minutes (max_train_time_s caps it), then evaluate at 40 and 80 and print the table.
#   python -m helsa_torchrl.train +experiment=quickstart
# No worker processes: on 2 cores a multi-process collector takes ~50 s just to start.
name: quickstart
seed: 0
total_frames: 60000
num_workers: 0
device: auto
log_interval: 1024
checkpoint_interval: 10240
max_train_time_s: 240
eval_after_train: true
eval_cases: 20
eval_scales: [40, 80]
