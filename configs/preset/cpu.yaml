# @package _global_
# preset=cpu: a CPU-sized version of every experiment, to check the whole pipeline on a laptop or CI
# in minutes (not to reproduce the paper's numbers; use the GPU defaults for that).
# 32x32 frames; a small CNN (32 -> 15 -> 7 -> 5) whose decoder up-samples 2x2 -> 32x32 with
# resize-conv (about 10x faster than deconvolutions on XLA:CPU); float32 compute; 4 envs;
# 4000 env steps per stage, learning from step 1000, a test every 1000 steps.
network:
  conv_features: [16, 32, 32]
  conv_kernels: [4, 3, 3]
  conv_strides: [2, 2, 1]
  feature_dim: 64
  decoder_features: [64, 32, 16]
  decoder_upsample: resize_conv
  psi_hidden: 64
  dtype: float32
env:
  image_size: 32
run:
  num_envs: 4
  steps_per_stage: 4000
  eval_every: 1000
  eval_steps: 1600
  eval_envs: 8
  final_test_episodes: 50
  chunk_steps: 500
agent:
  batch_size: 32
  learning_starts: 1000
  replay_capacity: 5000
  target_update_every: 500
  eps_decay_steps: 2000
  supervised_samples: 4000
checkpoint:
  every_chunks: 4
