hydra:
  run:
    dir: multirun/gpu/map6_long/sf_rl
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${sfjax_job_subdir:${shard},${hydra:job.num},${task.name}/${hydra:runtime.choices.agent}/seed${seed}${sfjax_suffix:${hydra:job.override_dirname}}}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params: null
  help:
    app_name: ${hydra.job.name}
    header: '${hydra.help.app_name} is powered by Hydra.

      '
    footer: 'Powered by Hydra (https://hydra.cc)

      Use --hydra-help to view Hydra specific help

      '
    template: '${hydra.help.header}

      == Configuration groups ==

      Compose your configuration from those groups (group=option)


      $APP_CONFIG_GROUPS


      == Config ==

      Override anything in the config (foo.bar=value)


      $CONFIG


      ${hydra.help.footer}

      '
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: WARNING
      handlers:
      - console
      - file
    disable_existing_loggers: false
    loggers:
      sfjax:
        level: INFO
  env: {}
  mode: RUN
  searchpath: []
  callbacks: {}
  output_subdir: ${sfjax_output_subdir:${resume},${shard},${hydra:job.num},${hydra:mode}}
  overrides:
    hydra:
    - hydra.run.dir=multirun/gpu/map6_long/sf_rl
    - hydra.mode=RUN
    task:
    - task=map6
    - agent=sf_rl
    - resume=auto
    - log.progress=false
    - run.num_seeds=3
    - run.num_envs=80
    - run.steps_per_stage=150000
    - agent.target_update_every=1000
    - log.tensorboard=false
    - run.steps_per_stage=300000
  job:
    name: train
    chdir: null
    override_dirname: agent.target_update_every=1000,run.num_envs=80,run.num_seeds=3,run.steps_per_stage=150000,run.steps_per_stage=300000
    id: ???
    num: ???
    config_name: config
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys:
        - task
        - agent
        - seed
        - resume
        - shard
        - trainer
        - log.progress
        - log.tensorboard
        - log.plots
        - checkpoint.every_chunks
        - checkpoint.keep
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/main
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /work/main/configs
      schema: file
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: /work/main/multirun/gpu/map6_long/sf_rl
    choices:
      preset: null
      env: default
      task: map6
      agent: sf_rl
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: basic
      hydra/output: default
  verbose: false
