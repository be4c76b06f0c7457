# Command 3, on the same warm machine after the Map4 runs ended: map1_to_map2 for one seed timed
# with preset=gpu_fast, compile included (no compilation cache), the GPU to itself; then the
# one-seed update of the default and gpu_fast forms in one bench run (their ratio).
. docs/results/gpu_2026-12-24/env.sh
unset JAX_COMPILATION_CACHE_DIR
nvidia-smi --query-gpu=name --format=csv,noheader
/usr/bin/time -v python3 -m sfjax.train task=map1_to_map2 agent=sf_rl_transfer run.num_envs=80 \
    log.tensorboard=false log.progress=false preset=gpu_fast hydra.run.dir=$PWD/runs/timed \
    > $OUT/timed.log 2>&1
echo "== timed rc $? at $SECONDS s"; grep -E "Elapsed|Maximum resident" $OUT/timed.log; grep "done:" $OUT/timed.log | cut -c1-200
cp runs/timed/metrics.jsonl $OUT/timed_metrics.jsonl 2>/dev/null
timeout $((590 - SECONDS)) python3 -m sfjax.bench train --maze map1 --seeds 2 --no-chunks --num-envs 80 --reps 3 \
    --updates 200 --variants bfloat16-matmul,bfloat16-chain-gemm+mu16+sr --out $OUT/bench_1seed.json \
    > $OUT/bench_1seed.log 2>&1
echo "== bench rc $? at $SECONDS s"; grep -v -i warn $OUT/bench_1seed.log | tail -8
