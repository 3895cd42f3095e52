# The paper's training environment (IV-B): 40x40 map, 8 agents, obstacle density 0.2, FoV 11x11,
# 10x10 regions, at most 256 steps. Every option and its default lives in mapf_regions_env's EnvConfig
# and OptionsConfig (docs/env.md, docs/options.md); this file only writes out Table I's values for the
# 40x40 map where EnvConfig says null (the Table I value of whatever map is given).
defaults:
  - base_env
  - _self_

map_size: 40
num_agents: 8
max_episode_steps: 256
