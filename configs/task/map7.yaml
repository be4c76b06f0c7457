# @package _global_
# Map7, the second 'real' maze (paper: video only): as map6
task:
  name: map7
  stages: [map7]
  env_overrides: {obs: depth, depth_noise: kinect}
  stage_env_overrides: null
agent:
  lr: 5.0e-5
  learning_starts: 10000
