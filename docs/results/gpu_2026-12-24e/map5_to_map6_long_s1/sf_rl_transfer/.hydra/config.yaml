seed: 1
resume: auto
shard: null
trainer: sfjax.agent.trainer:make_stage
agent:
  kind: sf_rl
  transfer: sf_transfer
  lr: ${sfjax_depth_lr:${agent.kind}}
  batch_size: 64
  gamma: 0.99
  target_update_every: 1000
  update_every: 4
  learning_starts: 10000
  replay_capacity: 100000
  eps_start: 1.0
  eps_end: 0.1
  eps_decay_steps: 100000
  eps_eval: 0.0
  grad_clip: 10.0
  recon_weight: 1.0
  b_weight: 1.0
  train_old_heads: true
  huber_delta: 1.0
  double_dqn: false
  sf_omega_weight: 0.0
  sf_q_weight: 0.0
  supervised_samples: 160000
  replay_float_dtype: float16
  goal_ring_fraction: 0.25
  max_tasks: 4
  sf_reward_pairing: arrival
  goal_samples: 0
  goal_transitions: 0
  old_head_data: current
  old_task_eq: 0
  fused_update: true
  adam_impl: optax
  adam_mu_dtype: float32
  adam_mu_rounding: nearest
  weight_copy: true
network:
  conv_features:
  - 32
  - 64
  - 64
  conv_kernels:
  - 8
  - 4
  - 3
  conv_strides:
  - 4
  - 2
  - 1
  feature_dim: 512
  decoder_features:
  - 512
  - 256
  - 128
  - 64
  decoder_upsample: deconv
  psi_hidden: 512
  dtype: bfloat16
  depth_scale: 0.2
  conv_impl: matmul
  encoder_impl: null
  kernel_layout: hwio
run:
  num_envs: 80
  steps_per_stage: 150000
  stage_steps:
  - 150000
  - 300000
  eval_every: 10000
  eval_steps: 5000
  eval_envs: 64
  eval_tasks_together: false
  final_test_episodes: 50
  test_seed: 12345
  chunk_steps: 2000
  seed: ${seed}
  num_seeds: 3
  background_compile: true
task:
  name: map5_to_map6
  stages:
  - map5
  - map6
  env_overrides:
    obs: depth
  stage_env_overrides:
  - null
  - depth_noise: kinect
    image_bank: 100
checkpoint:
  every_chunks: 25
  keep: 2
log:
  progress: false
  tensorboard: false
  plots: true
env:
  image_size: null
  obs: null
  frame_stack: null
  renderer: null
  depth_noise: null
  step_limit: null
  goal_radius: null
  step_reward: null
  goal_reward: null
  collision_reward: null
  start_noise_xy: null
  start_noise_yaw: null
  solver_iterations: null
  solver_ls_iterations: null
  image_bank: null
  bank_noise_xy: null
  bank_noise_yaw: null
  bank_seed: null
  bank_dtype: null
  wall_height: null
  object_size: null
  object_height: null
  goal_radius_visual: null
  robot_radius: null
  robot_mass: null
  camera_height: null
  camera_forward: null
  camera_fovy: null
  timestep: null
  contact_condim: null
  contact_margin: null
  max_contacts: null
  actuator_kv: null
  wall_rgba: null
  floor_rgba: null
  goal_rgba: null
  substeps: null
  v_max: null
  w_max: null
  target_noise_xy: null
  target_noise_yaw: null
  cmd_noise_v: null
  cmd_noise_w: null
  min_range: null
  max_range: null
  sigma_a: null
  sigma_b: null
  sigma_z0: null
  grazing_deg: null
  edge_threshold: null
  edge_drop: null
  focal_px: null
  baseline: null
  disparity_step: null
