# The paper's training environment (IV-B): 40x40 map, 8 agents, obstacle density 0.2, FoV 11x11,
# 10x10 regions, at most 256 steps. The keys and their defaults are mapf_regions_env's EnvConfig and
# OptionsConfig (docs/env.md, docs/options.md); these values equal those defaults, with Table I's
# values for the 40x40 map written out where EnvConfig says null (tests/helsa/test_config.py pins it).
defaults:
  - base_env
  - _self_

map_size: 40
num_agents: 8
obstacle_density: 0.2
fov: 11
region_size: 10
max_episode_steps: 256
reward_mode: team
step_penalty: -0.025
subgoal_reward: 5.0
collision_penalty: -5.0
subgoal_reward_once: true
goal_approach: true
leave_part_farther: false   # true: heuristic channels point back into the part from just outside it (docs/env.md)
progress_reward: 0.0          # not in the paper: opt-in dense shaping (docs/env.md); 0 = the paper's rewards
heuristic_margin: 10
heuristic_cache_mb: 256.0
on_goal: stay                 # restart: lifelong episodes, a new goal on arrival (docs/env.md)
goal_sequences: ""            # with restart: a goal-sequence file (docs/env.md)
# options (upper) level
region_view: 5
extrinsic_reward: 1.0
region_progress_reward: 0.0   # not in the paper: opt-in shaping of F (docs/options.md); 0 = the paper's F
invalid_subgoal: shortest_route  # a direction action_mask forbids -> the shortest-route one, flagged
