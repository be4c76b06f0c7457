# @package _global_
# Map5, the simulated depth maze (Sec. VI-A); depth lr 5e-5 (paper)
task:
  name: map5
  stages: [map5]
  env_overrides: {obs: depth}
  stage_env_overrides: null
agent:
  lr: ${sfjax_depth_lr:${agent.kind}}   # 5e-5 for the RL agents on depth (paper); supervised keeps 2.5e-4
