# @package _global_
# Map7, the second 'real' maze (paper: video only): as map6
task:
  name: map7
  stages: [map7]
  env_overrides: {obs: depth, depth_noise: kinect}
  stage_env_overrides: null
agent:
  lr: ${sfjax_depth_lr:${agent.kind}}   # 5e-5 for the RL agents on depth (paper); supervised keeps 2.5e-4
  learning_starts: 10000
