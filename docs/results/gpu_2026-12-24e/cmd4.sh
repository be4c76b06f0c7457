# Device command 4: the same warm machine
# waits for the seed=1 depth runs and packs them into $OUT/depth_long_s1.tgz.
source docs/results/gpu_2026-12-24e/env.sh
scripts/gpu_wait.sh 580 depth_long_s1; echo wait_rc=$?
tail -n 3 multirun/gpu/map5_to_map6_long_s1/sf_rl_transfer.log multirun/gpu/map6_long_s1/sf_rl.log
