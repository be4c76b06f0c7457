# Command 1. The GPU alone first: the update at 32 seeds with phi's conv_2 alone as XLA's GEMM
# (+conv2mm) against the chain and the default. If that form runs 2,900 updates/s or more, Map3
# SF-RL seeds 0-11 in it (two detached 6-seed runs) and beside them the trainer's updates against
# float32 on states 0 and 1; otherwise the GPU alone for the update-error diagnostics.
. docs/results/gpu_2026-12-23b/env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
timeout 230 python3 -m sfjax.bench train --maze map3 --seeds 32 --no-chunks --no-1seed --num-envs 80 --reps 3 \
    --updates 100 --variants bfloat16-matmul+cast,bfloat16-chain-gemm+mu16,bfloat16-chain-gemm+mu16+conv2mm \
    --out $OUT/bench_conv2mm.json 2>&1 | grep -v -i warn | tail -12
echo "== bench train done at $SECONDS s"
RATE=$(python3 -c "import json; print(int(json.load(open('$OUT/bench_conv2mm.json'))['train.sf.updates_per_s.bfloat16-chain-gemm+mu16+conv2mm']['value']))" 2>/dev/null || echo 0)
echo "== conv2mm rate $RATE"
if (( RATE >= 2900 )); then
  GPU_RUNS_TAG=conv2mm_s0 scripts/gpu_runs.sh --detach map3 580 sf_rl@0.4 $O6 seed=0 $CONV2MM
  GPU_RUNS_TAG=conv2mm_s6 scripts/gpu_runs.sh --detach map3 580 sf_rl@0.4 $O6 seed=6 $CONV2MM
  export XLA_PYTHON_CLIENT_MEM_FRACTION=0.1
fi
for S in 0 1; do
  (( SECONDS > 470 )) && break
  timeout $((575 - SECONDS)) python3 scripts/update_error.py --at 10,50 --seed $S \
      --forms bfloat16-matmul,bfloat16-chain-gemm+mu16+conv2mm --out $OUT/update_error_s$S.json > $OUT/update_error_s$S.log 2>&1
  echo "== update_error seed $S rc $? at $SECONDS s"; grep -A3 "form against" $OUT/update_error_s$S.log | head -5
done
(( RATE >= 2900 )) && scripts/gpu_wait.sh $((590 - SECONDS)) map3_conv2mm
echo "== end at $SECONDS s"
