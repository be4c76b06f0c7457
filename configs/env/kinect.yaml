# @package env
# Depth frames with the simulated kinect noise model on every stage
defaults:
  - default
  - _self_
obs: depth
depth_noise: kinect
