# @package _global_
# Heldout1 (sfjax/mazes/maps/heldout1.txt): our own maze, the held-out check of SF-RL's default form
task:
  name: heldout1
  stages: [heldout1]
  env_overrides: null
  stage_env_overrides: null
