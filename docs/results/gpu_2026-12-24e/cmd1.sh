# Device command 1 (forty-third session): Fig. 9 at a length where "satisfactory" can be reached.
# SF-RL-Transfer Map5 (150k, depth) -> Map6 (300k, the image bank) and SF-RL on Map6 from scratch
# (300k), detached side by side; each run gets the pose analysis (Fig. 7) at its end. Waits 570 s.
source docs/results/gpu_2026-12-24e/env.sh; nvidia-smi --query-gpu=name --format=csv,noheader | tee $OUT/device1.txt
GPU_RUNS_TAG=long SFJAX_POSE=1 scripts/gpu_runs.sh --detach map5_to_map6 1450 sf_rl_transfer@0.5 $O 'run.stage_steps=[150000,300000]'
GPU_RUNS_TAG=long SFJAX_POSE=1 scripts/gpu_runs.sh --detach map6 1450 sf_rl@0.35 $O run.steps_per_stage=300000
scripts/gpu_wait.sh 570 depth_long; echo wait_rc=$?
tail -n 3 multirun/gpu/map5_to_map6_long/sf_rl_transfer.log multirun/gpu/map6_long/sf_rl.log
