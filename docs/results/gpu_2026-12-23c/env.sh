# Sourced by every device command of this session: the wheels, the paths, the run overrides.
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl 2>/dev/null
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 PYTHON=python3 JAX_COMPILATION_CACHE_DIR=$PWD/.jaxcache
O12="run.num_seeds=12 run.num_envs=80 run.steps_per_stage=150000 agent.target_update_every=1000 log.tensorboard=false"
# The chain with Adam's mu in bf16 rounded stochastically (the bench's bfloat16-chain-gemm+mu16+sr)
SR="network.conv_impl=chain network.kernel_layout=gemm agent.adam_mu_dtype=bfloat16 agent.adam_mu_rounding=stochastic"
