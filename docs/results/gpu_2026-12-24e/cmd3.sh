# Device command 3 (the same warm H200): three more seeds of each Fig. 9 run (seed=1), the same
# protocol, detached side by side, bounded at 820 s; waits 570 s (command 4: cmd4.sh waits on).
source docs/results/gpu_2026-12-24e/env.sh
GPU_RUNS_TAG=long_s1 SFJAX_POSE=1 scripts/gpu_runs.sh --detach map5_to_map6 820 sf_rl_transfer@0.5 $O seed=1 'run.stage_steps=[150000,300000]'
GPU_RUNS_TAG=long_s1 SFJAX_POSE=1 scripts/gpu_runs.sh --detach map6 820 sf_rl@0.35 $O seed=1 run.steps_per_stage=300000
scripts/gpu_wait.sh 570 depth_long_s1; echo wait_rc=$?
tail -n 2 multirun/gpu/map5_to_map6_long_s1/sf_rl_transfer.log multirun/gpu/map6_long_s1/sf_rl.log
