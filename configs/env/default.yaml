# @package env
# make_env overrides for every stage: the keys of sfjax.mazes.env.config_keys() (flat names).
# null = not overridden (the map's layout header, then the EnvConfig default, applies). These win
# over the task's env_overrides / stage_env_overrides. The defaults are in the comments.
# tests/test_cli.py checks that this file lists exactly config_keys().
# -- env.EnvConfig
image_size: null            # 64
obs: null                   # gray
frame_stack: null           # 4
renderer: null              # fused
depth_noise: null           # none
step_limit: null            # 200
goal_radius: null           # 0.5
step_reward: null           # -0.04
goal_reward: null           # 1.0
collision_reward: null      # -0.96
start_noise_xy: null        # 0.05
start_noise_yaw: null       # 0.05
solver_iterations: null     # 4
solver_ls_iterations: null  # 4 (was 8 until 2026-12-23; the same dynamics, tests/test_env.py)
image_bank: null            # 0 (live rendering; > 0: frames per (cell, heading) of a recorded bank)
bank_noise_xy: null         # 0.05
bank_noise_yaw: null        # 0.05
bank_seed: null             # 0
bank_dtype: null            # float16
# -- world.WorldConfig
wall_height: null           # 1.5
object_size: null           # 0.8
object_height: null         # 0.8
goal_radius_visual: null    # 0.25
robot_radius: null          # 0.24
robot_mass: null            # 9.0
camera_height: null         # 0.3
camera_forward: null        # 0.0
camera_fovy: null           # 75.0
timestep: null              # 0.1
contact_condim: null        # 3
contact_margin: null        # 0.2
max_contacts: null          # 4 (nearest contacts MJX solves; 0 = every robot-box pair)
actuator_kv: null           # 400.0
wall_rgba: null             # (0.62, 0.62, 0.66, 1.0)
floor_rgba: null            # (0.82, 0.78, 0.7, 1.0)
goal_rgba: null             # (0.1, 0.85, 0.2, 1.0)
# -- robot.RobotConfig
substeps: null              # 10
v_max: null                 # 1.2
w_max: null                 # 5.2
target_noise_xy: null       # 0.05
target_noise_yaw: null      # 0.05
cmd_noise_v: null           # 0.02
cmd_noise_w: null           # 0.02
# -- depth_noise.KinectConfig
min_range: null             # 0.5
max_range: null             # 4.5
sigma_a: null               # 0.0012
sigma_b: null               # 0.0019
sigma_z0: null              # 0.4
grazing_deg: null           # 78.0
edge_threshold: null        # 0.1
edge_drop: null             # 0.5
focal_px: null              # 580.0
baseline: null              # 0.075
disparity_step: null        # 0.125
