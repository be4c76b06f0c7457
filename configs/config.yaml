# sfjax training config (Hydra). `python -m sfjax.train task=map3_to_map4 agent=sf_rl seed=3`
#
# Every default lives in the dataclasses: sfjax/agent/config.py (agent: AgentConfig, network:
# NetworkConfig, run: RunConfig, task: TaskConfig) and sfjax/cli/compose.py (the top-level keys
# seed / resume / shard / trainer, checkpoint: CheckpointConfig, log: LogConfig). sfjax_schema is
# made from them (TrainSchema) and type-checks every value. `env` holds make_env overrides (keys
# of sfjax.mazes.env.config_keys(); null = not overridden, the layout header / EnvConfig default
# applies). Precedence, lowest first: the dataclasses, this file, agent/, task/, env/, preset/,
# the command line. `python -m sfjax.train --cfg job` prints the composed config.
defaults:
  - sfjax_schema
  - _self_
  - agent: sf_rl
  - task: map1
  - env: default
  - preset: null          # preset=cpu: a tiny network and few steps, runs on a CPU in minutes

run:
  seed: ${seed}           # set it with the top-level `seed=`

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
        exclude_keys: [task, agent, seed, resume, shard, trainer, log.progress, log.tensorboard, log.plots, log.media, log.wandb, log.wandb_project, log.wandb_entity, log.wandb_mode, checkpoint.every_chunks, checkpoint.keep]
