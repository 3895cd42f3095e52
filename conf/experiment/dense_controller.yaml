# @package _global_
# Makes a controller for the field's dense benchmark (measured, not shipped): the pretrained_flat
# recipe (flat imitation, priority and intent marks, sampled moves with the occupied penalty 6, COMA
# fine-tuning off) with LaCAM as the teacher (complete where PIBT livelocks) on a mix of the map
# families of the dense suite plus the paper's sparse random maps, and DAgger rounds in which the
# policy drives and LaCAM replans from every state it reaches. Flat: a 20x20 map holds only four
# 10x10 regions, so every subgoal is the goal.
#   OMP_NUM_THREADS=1 python -m helsa_torchrl.train +experiment=dense_controller
#   python -m helsa_torchrl.evaluate checkpoint=RUN/policy.pt suite=dense
# Minibatches are 16 frames (4 slices of 4 steps): a frame holds every agent of the map (up to 128).
defaults:
  - pretrained_flat
  - _self_

name: dense_controller
max_train_time_s: 1500          # no DAgger round starts after it

algorithm:
  imitation:
    expert: lacam
    teacher_time_limit: 5.0
    episodes: 96                # 16 per mix item
    batch_size: 16
    slice_len: 4
    buffer_size: 4000           # frames per agent count
    dagger_rounds: 8
    dagger_episodes: 12
    dagger_driver: eval
    mix:
      - {family: random, num_agents: 64}
      - {family: maze, num_agents: 48}
      - {family: warehouse, num_agents: 128}
      - {family: city, num_agents: 128}
      - {family: random, map_size: 40, num_agents: 8}
      - {family: random, map_size: 80, num_agents: 32}
