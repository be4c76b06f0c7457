# Device command 1 (forty-second session, a fresh H200): SF-RL-Transfer on Map3 -> Map4 with a
# Map4 stage of 600,000 env steps, detached; waits 570 s.
source docs/results/gpu_2026-12-24d/env.sh; nvidia-smi --query-gpu=name --format=csv,noheader
GPU_RUNS_TAG=600k scripts/gpu_runs.sh --detach map3_to_map4 1450 sf_rl_transfer@0.6 $O 'run.stage_steps=[150000,600000]'
scripts/gpu_wait.sh 570 map3_to_map4_600k; echo wait_rc=$?
