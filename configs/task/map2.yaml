# @package _global_
# Map2 = Map1 with three walls added, trained from scratch
task:
  name: map2
  stages: [map2]
  env_overrides: null
  stage_env_overrides: null
