# @package _global_
# A smoke task for CPUs: Map1 -> Map2 with 50-step episodes; use with preset=cpu
task:
  name: tiny
  stages: [map1, map2]
  env_overrides: {step_limit: 50}
  stage_env_overrides: null
