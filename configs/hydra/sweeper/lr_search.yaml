# hydra/sweeper=lr_search: an Optuna (TPE) search of agent.lr, one training per trial; the
# objective is the mean test reward of the last stage's final tests over the run's members
# (sfjax.train, _objective), maximised.
#   python -m sfjax.train -m hydra/sweeper=lr_search task=map1 agent=sf_rl run.num_seeds=4 \
#       hydra.sweeper.n_trials=12
defaults:
  - optuna
  - override sampler: tpe
  - _self_

direction: maximize
study_name: sfjax_lr
n_trials: 12
n_jobs: 1
sampler:
  seed: 0
params:
  agent.lr: tag(log, interval(1e-5, 1e-3))
