# Sourced by every device command of this session: the wheels, the paths, the run overrides.
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl 2>/dev/null
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 PYTHON=python3 JAX_COMPILATION_CACHE_DIR=$PWD/.jaxcache
# the depth runs' protocol (Fig. 4's, as docs/results/depth_2026-12-13 with 150,000 steps a stage)
O="run.num_seeds=3 run.num_envs=80 run.steps_per_stage=150000 agent.target_update_every=1000 log.tensorboard=false"
