# Command 1. SF-RL and DQN on Map4 from scratch, seeds 0-2 vmapped, 600,000 env steps (4x the
# published runs'; the exploration schedule is in absolute steps, so their first 150,000 steps
# follow the same schedule as the 150,000-step runs), detached side by side, budget 1,450 s.
. docs/results/gpu_2026-12-24/env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
GPU_RUNS_TAG=600k scripts/gpu_runs.sh --detach map4 1450 sf_rl@0.3,dqn@0.2 $O run.steps_per_stage=600000
scripts/gpu_wait.sh $((585 - SECONDS)) map4_600k
echo "== end at $SECONDS s"
