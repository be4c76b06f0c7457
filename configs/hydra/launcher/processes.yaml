# hydra/launcher=processes: the jobs of a -m sweep in several processes of one machine (joblib).
#   XLA_PYTHON_CLIENT_MEM_FRACTION=0.3 python -m sfjax.train -m hydra/launcher=processes \
#       task=map1 agent=sf_rl,dqn seed=0 run.num_seeds=4 hydra.launcher.n_jobs=2
# Each process holds its own device memory: on one GPU give each a fraction
# (XLA_PYTHON_CLIENT_MEM_FRACTION, 0.9 / n_jobs); CUDA_VISIBLE_DEVICES applies to all of them.
defaults:
  - joblib
  - _self_

n_jobs: 2
