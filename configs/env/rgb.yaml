# @package env
# RGB frames (3 channels per frame) instead of the default grayscale
defaults:
  - default
  - _self_
obs: rgb
