# @package _global_
# Map3, open rooms with cubes (Sec. V-D; Table 1 'Testing on Map3')
task:
  name: map3
  stages: [map3]
  env_overrides: null
  stage_env_overrides: null
