# Sourced by every device command of this session: the wheels, the paths.
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl 2>/dev/null
export PYTHONPATH=/tmp/site:$PWD:$PWD/scripts PYTHONUNBUFFERED=1 PYTHON=python3 JAX_COMPILATION_CACHE_DIR=$PWD/.jaxcache
# scripts/bank_map.py at the GPU runs' size: the paper's network at 2.5e-5, 64 x 64 gray, the live MJX env, 80 envs a seed
B="python3 scripts/bank_map.py --net paper --image-size 64 --obs gray --image-bank 0 --num-envs 80 --seeds 3 --pose-horizon 0"
