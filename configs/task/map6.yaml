# @package _global_
# Map6, the 'real' maze: depth with simulated kinect noise, learning from 1e4 steps (Sec. VI-B, Fig. 6 'SF-RL')
# image_bank: 100 = the paper's real-robot protocol: it trained "on pre-recorded images at every position
# and direction the robot can reach (100 per position and direction, randomly perturbed pose)", so Map6 is a
# lattice env observing 100 recorded kinect frames per (cell, heading) (sfjax/mazes/image_bank.py; docs/MAPS.md).
# env.image_bank=0 gives the live MJX robot instead.
task:
  name: map6
  stages: [map6]
  env_overrides: {obs: depth, depth_noise: kinect, image_bank: 100}
  stage_env_overrides: null
agent:
  lr: ${sfjax_depth_lr:${agent.kind}}   # 5e-5 for the RL agents on depth (paper); supervised keeps 2.5e-4
  learning_starts: 10000
