# sfjax training config (Hydra). `python -m sfjax.train task=map3_to_map4 agent=sf_rl seed=3`
#
# The sections agent / network / run / task mirror the dataclasses of sfjax/agent/config.py field
# for field (tests/test_cli.py checks keys and defaults); `env` holds make_env overrides (keys of
# sfjax.mazes.env.config_keys(); null = not overridden, the layout header / EnvConfig default
# applies). Precedence, lowest first: this file, agent/, task/, env/, preset/, the command line.
defaults:
  - _self_
  - agent: sf_rl
  - task: map1
  - env: default
  - preset: null          # preset=cpu: a tiny network and few steps, runs on a CPU in minutes

seed: 0                   # training seed (run.seed); must differ from run.test_seed
resume: false             # false | true (continue the run in the run dir) | auto (continue or start) | /path/to/run
shard: null               # "i/n" in a -m sweep: run only the jobs with job.num % n == i (see docs/TRAINING.md)
trainer: sfjax.agent.trainer:make_stage   # import path of make_stage (tests inject a fake one here)

agent:                    # sfjax.agent.config.AgentConfig
  kind: sf_rl             # sf_rl | dqn | supervised
  transfer: none          # none | sf_transfer | omega | omega_psi | finetune | fix_features
  lr: 2.5e-5
  batch_size: 64
  gamma: 0.99
  target_update_every: 5000
  update_every: 4
  learning_starts: 30000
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
  double_dqn: false         # SF-RL too: a* of Eq. 6 from the online ψ
  sf_omega_weight: 0.0      # SF-RL: Eq. 6's TD error counted once more along ω, weight λ (0: the paper; config.py)
  sf_q_weight: 0.0          # SF-RL: a DQN loss on Q = ψᵀω whose gradient reaches φ too (0: the paper; config.py)
  supervised_samples: 160000
  replay_float_dtype: float16  # float16 | float32: how depth frames are stored in the replay (config.py)
  goal_ring_fraction: 0.25    # goal-arrival frames kept per env, as a fraction of the replay's steps (config.py)
  max_tasks: 4
  sf_reward_pairing: arrival  # arrival | leaving (which state a reward belongs to; see config.py)
  goal_samples: 0             # SF-RL: goal arrivals added to every D_R batch (0: uniform D_R; config.py)
  goal_transitions: 0         # SF-RL: goal-arrival transitions added to every D_T batch (0: uniform D_T)
  old_head_data: current      # current | own (Eq. 10 data of the old heads)
  old_task_eq: 0              # 0 (auto) | 8 | 9 (old-task Q at test time)
  fused_update: true          # SF-RL: Eq. 6 and Eq. 7 steps from one pass on one shared batch (config.py)
  adam_mu_dtype: float32      # float32 | bfloat16: the dtype Adam's μ is stored in (agent/config.py)
  adam_mu_rounding: nearest   # nearest | stochastic: how a bf16 μ is rounded when stored (agent/config.py)
  weight_copy: true          # bf16 copy of the weights (and ψ⁻) kept for the forward passes (agent/update.py)

network:                  # sfjax.agent.config.NetworkConfig
  conv_features: [32, 64, 64]
  conv_kernels: [8, 4, 3]
  conv_strides: [4, 2, 1]
  feature_dim: 512
  decoder_features: [512, 256, 128, 64]
  decoder_upsample: deconv    # deconv | resize_conv
  psi_hidden: 512
  dtype: bfloat16             # float32 | bfloat16 | float16
  depth_scale: 0.2
  conv_impl: matmul           # matmul | implicit | chain | xla: the same layers, as GEMMs, Pallas kernels or lax convs (config.py)
  kernel_layout: hwio         # hwio | gemm: deconv kernels stored as nn.ConvTranspose's or in their GEMM's order (matmul, implicit; config.py)

run:                      # sfjax.agent.config.RunConfig
  num_envs: 16
  steps_per_stage: 300000
  stage_steps: null       # env steps of each stage, one per stage, e.g. [150000, 600000]; null: steps_per_stage for every stage
  eval_every: 10000
  eval_steps: 5000
  eval_envs: 64           # lock-step test envs; same statistic, fewer latency-bound iterations (config.py)
  final_test_episodes: 50
  test_seed: 12345
  chunk_steps: 2000
  seed: ${seed}           # set it with the top-level `seed=`
  num_seeds: 1            # vmapped seeds seed..seed+num_seeds-1, each with the keys of that seed alone
  background_compile: true  # compile the stage's tests and chunk (and the next stage's) in worker threads

task:                     # sfjax.agent.config.TaskConfig (task/ files set it)
  name: map1
  stages: [map1]          # registered maps (sfjax.mazes.registered()) or layout file paths
  env_overrides: null     # make_env overrides for every stage
  stage_env_overrides: null   # list, one dict (or null) per stage, applied after env_overrides

checkpoint:
  every_chunks: 25        # orbax checkpoint every N chunks of run.chunk_steps, and at every stage end
  keep: 2                 # keep the last N checkpoints

log:
  progress: true          # tqdm bar with steps/s and ETA (stderr)
  tensorboard: true       # tensorboardX events under <run dir>/tb
  plots: true             # learning-curve PNGs at the end of every stage

hydra:
  run:
    dir: ${sfjax_run_dir:${resume},runs/${task.name}/${hydra:runtime.choices.agent}/seed${seed}${sfjax_suffix:${hydra:job.override_dirname}}}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}   # git-ignored
    subdir: ${sfjax_job_subdir:${shard},${hydra:job.num},${task.name}/${hydra:runtime.choices.agent}/seed${seed}${sfjax_suffix:${hydra:job.override_dirname}}}
  output_subdir: ${sfjax_output_subdir:${resume},${shard},${hydra:job.num},${hydra:mode}}
  job_logging:                    # the run's log lines; orbax / absl / JAX chatter only from WARNING
    root:
      level: WARNING
    loggers:
      sfjax:
        level: INFO
  job:
    name: train
    config:
      override_dirname:
        kv_sep: "="
        item_sep: ","
        exclude_keys: [task, agent, seed, resume, shard, trainer, log.progress, log.tensorboard, log.plots, checkpoint.every_chunks, checkpoint.keep]
