# @package _global_
# Sim -> real on the second real maze Map7; as map5_to_map6 (Map7 from a recorded image bank, image_bank: 100)
task:
  name: map5_to_map7
  stages: [map5, map7]
  env_overrides: {obs: depth}
  stage_env_overrides: [null, {depth_noise: kinect, image_bank: 100}]
agent:
  lr: ${sfjax_depth_lr:${agent.kind}}   # 5e-5 for the RL agents on depth (paper); supervised keeps 2.5e-4
  learning_starts: 10000
