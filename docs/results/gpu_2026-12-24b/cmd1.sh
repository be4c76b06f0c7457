# Command 1. SF-RL on Map4 from scratch, seeds 0-2 vmapped, 600,000 env steps, the default form,
# with the goal options: both (gs_gt) and goal_samples alone (gs), detached side by side, budget
# RUN_BUDGET s each (1,300 unless the command line sets it lower, by the device time left; a run
# cut short writes a checkpoint and its rows so far). The uniform baseline: gpu_2026-12-24's
# map4_600k (0/150). SOLO=1 starts only gs_gt; STEPS sets its steps (600,000 unless set lower,
# by the device time left, so that its final test runs).
. docs/results/gpu_2026-12-24b/env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
GPU_RUNS_TAG=gs_gt scripts/gpu_runs.sh --detach map4 ${RUN_BUDGET:-1300} sf_rl@0.4 $O run.steps_per_stage=${STEPS:-600000} agent.goal_samples=16 agent.goal_transitions=16
[ -n "${SOLO:-}" ] || GPU_RUNS_TAG=gs scripts/gpu_runs.sh --detach map4 ${RUN_BUDGET:-1300} sf_rl@0.4 $O run.steps_per_stage=600000 agent.goal_samples=16
scripts/gpu_wait.sh $((585 - SECONDS)) map4_goal
echo "== end at $SECONDS s"
