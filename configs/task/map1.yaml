# @package _global_
# Map1, the base maze (Sec. V-C; Table 1 'Testing on Map1')
task:
  name: map1
  stages: [map1]
  env_overrides: null
  stage_env_overrides: null
