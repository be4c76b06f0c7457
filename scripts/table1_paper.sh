#!/usr/bin/env bash
# Table 1 and Fig. 4 at the paper's length with the defaults, one group of runs at a time on one GPU:
# every learned method but the supervised learner, 3 vmapped seeds a run (seed=0), 80 envs a seed,
# preset=gpu_fast, 300,000 env steps a stage (the defaults: target period 1,250, old tasks by Eq. 9),
# 50-start final tests from run.test_seed. A group is at most two runs (four on one card ran at a
# quarter of the speed each, docs/results/gpu_2026-12-25c): two runs of 600,000 env steps took
# about 1,200 s together on one H200.
#   scripts/table1_paper.sh [--out DIR] GROUP BUDGET_S      GROUP: m12 m34 m12_fix m34_fix m2 m4
# starts the group detached (scripts/gpu_runs.sh --detach; scripts/gpu_wait.sh waits for it); the
# run dirs are under multirun/gpu/TASK_d300/. The same command again continues the group (resume=auto).
set -eu
out=()
if [ "${1:-}" = "--out" ]; then out=(--out "$2"); shift 2; fi
g=${1:?usage: scripts/table1_paper.sh [--out DIR] GROUP BUDGET_S} b=${2:?usage: scripts/table1_paper.sh [--out DIR] GROUP BUDGET_S}
C="preset=gpu_fast log.tensorboard=false run.num_envs=80 run.num_seeds=3 seed=0"
export GPU_RUNS_TAG=d300
R="scripts/gpu_runs.sh ${out[*]} --detach"
case $g in
  m12) $R map1_to_map2 "$b" sf_rl_transfer@0.5,dqn_finetune@0.38 $C ;;
  m34) $R map3_to_map4 "$b" sf_rl_transfer@0.5,dqn_finetune@0.38 $C ;;
  m12_fix) $R map1_to_map2 "$b" dqn_fixfeature@0.45 $C ;;
  m34_fix) $R map3_to_map4 "$b" dqn_fixfeature@0.45 $C ;;
  m2) $R map2 "$b" sf_rl@0.4,dqn@0.3 $C ;;  # from scratch, the transfer's new-stage budget
  m4) $R map4 "$b" sf_rl@0.4,dqn@0.3 $C ;;
  *) echo "table1_paper: unknown group '$g' (m12 m34 m12_fix m34_fix m2 m4)" >&2; exit 2 ;;
esac
