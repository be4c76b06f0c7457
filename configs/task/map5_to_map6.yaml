# @package _global_
# Sim -> real: noise-free simulated depth on Map5, then Map6 with kinect noise (Sec. VI-B, Fig. 6 'SF-RL-Transfer')
# Map5 is the live simulator; Map6 uses image_bank: 100, the paper's real-robot protocol ("pre-recorded images
# at every position and direction the robot can reach (100 per position and direction, randomly perturbed
# pose)"): a lattice env observing 100 recorded kinect frames per (cell, heading) (sfjax/mazes/image_bank.py).
task:
  name: map5_to_map6
  stages: [map5, map6]
  env_overrides: {obs: depth}
  stage_env_overrides: [null, {depth_noise: kinect, image_bank: 100}]
agent:
  lr: ${sfjax_depth_lr:${agent.kind}}   # 5e-5 for the RL agents on depth (paper); supervised keeps 2.5e-4
  learning_starts: 10000
