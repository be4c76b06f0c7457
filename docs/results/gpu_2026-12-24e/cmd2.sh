# Device command 2 (and 3, the same text, while gpu_wait returns nonzero): the same warm machine
# waits for both depth runs and packs them into $OUT/depth_long.tgz.
source docs/results/gpu_2026-12-24e/env.sh
scripts/gpu_wait.sh 580 depth_long; echo wait_rc=$?
tail -n 3 multirun/gpu/map5_to_map6_long/sf_rl_transfer.log multirun/gpu/map6_long/sf_rl.log
