# @package _global_
# Transfer Map1 -> Map2 (Sec. V-C2, Fig. 4a, Table 1 top)
task:
  name: map1_to_map2
  stages: [map1, map2]
  env_overrides: null
  stage_env_overrides: null
