# Device command 2 (forty-first session, the same warm H100): map1_to_map2 for one seed, timed, in
# preset=gpu_fast (the chain, kernel_layout=gemm, Adam's μ in bf16 rounded stochastically); no
# compilation cache.
source docs/results/gpu_2026-12-24c/env.sh
unset JAX_COMPILATION_CACHE_DIR
nvidia-smi --query-gpu=name --format=csv,noheader | tee $OUT/device2.txt
/usr/bin/time -v python3 -m sfjax.train task=map1_to_map2 agent=sf_rl_transfer run.num_envs=80 \
    log.tensorboard=false log.progress=false preset=gpu_fast hydra.run.dir=$PWD/runs/timed > $OUT/time_and_train.log 2>&1
tail -n 25 $OUT/time_and_train.log
tar czf $OUT/map1_to_map2_timed.tgz --exclude=checkpoints --exclude=tb -C runs timed
