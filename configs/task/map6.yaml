# @package _global_
# Map6, the 'real' maze: depth with simulated kinect noise, learning from 1e4 steps (Sec. VI-B, Fig. 6 'SF-RL')
task:
  name: map6
  stages: [map6]
  env_overrides: {obs: depth, depth_noise: kinect}
  stage_env_overrides: null
agent:
  lr: ${sfjax_depth_lr:${agent.kind}}   # 5e-5 for the RL agents on depth (paper); supervised keeps 2.5e-4
  learning_starts: 10000
