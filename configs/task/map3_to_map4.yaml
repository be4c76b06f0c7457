# @package _global_
# Transfer Map3 -> Map4 (Sec. V-D, Fig. 4b, Table 1 bottom)
task:
  name: map3_to_map4
  stages: [map3, map4]
  env_overrides: null
  stage_env_overrides: null
