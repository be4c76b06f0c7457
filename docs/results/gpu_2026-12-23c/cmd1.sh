# Command 1. The GPU alone first: the update at 32 seeds with Adam's mu rounded stochastically
# (+sr) against the chain and the default. Then, detached, Map3 SF-RL in 12-seed runs side by side:
# the +sr form on seeds 0-11, and the default form on seeds 12-23 (a fresh sample of the default,
# against which the earlier seeds 0-11 may have been a lucky draw); beside them, on a
# small share, the trainer's updates against float32 on state 0 with and without +sr.
. docs/results/gpu_2026-12-23c/env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
timeout 230 python3 -m sfjax.bench train --maze map3 --seeds 32 --no-chunks --no-1seed --num-envs 80 --reps 3 \
    --updates 100 --variants bfloat16-matmul+cast,bfloat16-chain-gemm+mu16,bfloat16-chain-gemm+mu16+sr \
    --out $OUT/bench_sr.json 2>&1 | grep -v -i warn | tail -12
echo "== bench train done at $SECONDS s"
GPU_RUNS_TAG=sr_s0 scripts/gpu_runs.sh --detach map3 1000 sf_rl@0.4 $O12 seed=0 $SR
GPU_RUNS_TAG=default_s12 scripts/gpu_runs.sh --detach map3 1000 sf_rl@0.4 $O12 seed=12
XLA_PYTHON_CLIENT_MEM_FRACTION=0.08 timeout $((560 - SECONDS)) python3 scripts/update_error.py --at 10,50 --seed 0 \
    --forms bfloat16-matmul,bfloat16-chain-gemm+mu16,bfloat16-chain-gemm+mu16+sr --out $OUT/update_error_sr.json \
    > $OUT/update_error_sr.log 2>&1
echo "== update_error rc $? at $SECONDS s"; grep -A4 "form against" $OUT/update_error_sr.log | head -8
scripts/gpu_wait.sh $((590 - SECONDS)) map3_sr
echo "== end at $SECONDS s"
