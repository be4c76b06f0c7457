# @package _global_
# Map4 = Map3 with the cubes moved and the goal hidden, from scratch
task:
  name: map4
  stages: [map4]
  env_overrides: null
  stage_env_overrides: null
