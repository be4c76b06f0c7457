# Device command 3 (forty-second session, the same warm H200): the one-seed update of
# preset=gpu_fast against the bf16 matmul alone (bench train), then map1_to_map2 for one seed,
# timed, in preset=gpu_fast with no compilation cache.
source docs/results/gpu_2026-12-24d/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | tee $OUT/device3.txt
python3 -m sfjax.bench train --maze map1 --seeds 2 --no-chunks --num-envs 80 --reps 3 --updates 200 \
    --variants bfloat16-matmul,bfloat16-chain-gemm+mu16+sr --out $OUT/bench_train.json > $OUT/bench_train.log 2>&1
tail -n 8 $OUT/bench_train.log
unset JAX_COMPILATION_CACHE_DIR
/usr/bin/time -v python3 -m sfjax.train task=map1_to_map2 agent=sf_rl_transfer run.num_envs=80 \
    log.tensorboard=false log.progress=false preset=gpu_fast hydra.run.dir=$PWD/runs/timed > $OUT/time_and_train.log 2>&1
tail -n 25 $OUT/time_and_train.log
tar czf $OUT/map1_to_map2_timed.tgz --exclude=checkpoints --exclude=tb -C runs timed
