# @package env
# Noise-free depth frames (float32 metres) on every stage
defaults:
  - default
  - _self_
obs: depth
