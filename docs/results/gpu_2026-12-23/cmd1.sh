# Command 1, the GPU alone first: the update rate of the chain with XLA's encoder (+encmm) at 32
# seeds; a test's and an env step's latency with XLA's loops captured in CUDA graphs (WHILE,
# CONDITIONAL command buffers) against the default, and an env step with 4 line-search iterations. Then Map3 SF-RL seeds 0-11 in the +encmm form
# (two detached 6-seed runs) and beside them the trainer's updates against float32, four states.
. docs/results/gpu_2026-12-23/env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
timeout 220 python3 -m sfjax.bench train --maze map3 --seeds 32 --no-chunks --no-1seed --num-envs 80 --reps 3 \
    --updates 100 --variants bfloat16-matmul+cast,bfloat16-chain-gemm+mu16,bfloat16-chain-gemm+mu16+encmm \
    --out $OUT/bench_encmm.json 2>&1 | grep -v -i warn | tail -12
echo "== bench train done at $SECONDS s"
LOOPS=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL
for F in default loops; do
  [ $F = loops ] && export XLA_FLAGS=$LOOPS
  for E in 64 256; do
    timeout 60 python3 -m sfjax.bench eval --maze map1,map2 --reps 3 --num-envs 80 --eval-envs $E \
        --out $OUT/bench_eval_${F}_e$E.json 2>&1 | grep -v -i warn | tail -3
  done
  for LS in 8 4; do
    timeout 50 python3 -m sfjax.bench env --maze map1 --n 80 --only env.step --steps 50 --reps 3 \
        --env solver_ls_iterations=$LS --out $OUT/bench_env_${F}_ls$LS.json 2>&1 | grep -v -i warn | tail -2
  done
  echo "== $F done at $SECONDS s"
done
unset XLA_FLAGS
GPU_RUNS_TAG=encmm_s0 scripts/gpu_runs.sh --detach map3 580 sf_rl@0.4 $O6 seed=0 $ENCMM
GPU_RUNS_TAG=encmm_s6 scripts/gpu_runs.sh --detach map3 580 sf_rl@0.4 $O6 seed=6 $ENCMM
for S in 0 1 2 3; do
  (( SECONDS > 480 )) && break
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.1 timeout $((578 - SECONDS)) python3 scripts/update_error.py --at 10,50 --seed $S \
      --forms bfloat16-matmul,bfloat16-implicit-gemm,bfloat16-chain-gemm+mu16+encmm \
      --out $OUT/update_error_s$S.json > $OUT/update_error_s$S.log 2>&1
  echo "== update_error seed $S rc $? at $SECONDS s"; grep -A3 "form against" $OUT/update_error_s$S.log | head -8
done
scripts/gpu_wait.sh $((590 - SECONDS)) map3_encmm
