# @package _global_
# A new goal in the same maze (Sec. IV, the first kind of transfer: only the reward changes):
# Map1, then Map1 with the goal moved to the top-right corner (sfjax/mazes/maps/map1_goal2.txt).
# Meant for agent=sf_rl_omega (stage 2 learns only omega^k; psi, phi fixed) or sf_rl_omega_psi; any
# other agent runs it too (sf_rl_transfer: the full Eq. 10/11 transfer; dqn_finetune: finetuning).
task:
  name: map1_new_goal
  stages: [map1, map1_goal2]
  env_overrides: null
  stage_env_overrides: null
