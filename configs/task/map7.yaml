# @package _global_
# Map7, the second 'real' maze (paper: video only): as map6, including its real-robot protocol
# (image_bank: 100 recorded kinect frames per (cell, heading), sfjax/mazes/image_bank.py; the paper's
# video shows the robot trained this way on Map6 and Map7). env.image_bank=0 gives the live MJX robot.
task:
  name: map7
  stages: [map7]
  env_overrides: {obs: depth, depth_noise: kinect, image_bank: 100}
  stage_env_overrides: null
agent:
  lr: ${sfjax_depth_lr:${agent.kind}}   # 5e-5 for the RL agents on depth (paper); supervised keeps 2.5e-4
  learning_starts: 10000
