#!/usr/bin/env bash
# Table 1 and Fig. 4 with SF-RL's learning form on one GPU (docs/RESULTS.md): every learned method
# but the supervised learner, 3 vmapped seeds a run (seed=0), 80 envs, preset=gpu_fast, the target
# copied every PERIOD updates (default 1250: the paper's "every 5000 training steps" read as env
# steps, at one update per 4 of them), 50-start final tests from run.test_seed.
#   scripts/table1_runs.sh [--out DIR] BUDGET_S [PERIOD]
# starts them detached (scripts/gpu_runs.sh --detach); scripts/gpu_wait.sh waits for them; the run
# dirs are under multirun/gpu/. The same command again continues every run (resume=auto).
set -eu
out=()
if [ "${1:-}" = "--out" ]; then out=(--out "$2"); shift 2; fi
b=${1:?usage: scripts/table1_runs.sh [--out DIR] BUDGET_S [PERIOD]} period=${2:-1250}
C="preset=gpu_fast log.tensorboard=false run.num_envs=80 run.num_seeds=3 seed=0 agent.target_update_every=$period"
R=scripts/gpu_runs.sh
export GPU_RUNS_TAG=t$period
$R "${out[@]}" --detach map1_to_map2 "$b" sf_rl_transfer@0.12,dqn_finetune@0.08,dqn_fixfeature@0.08 $C 'run.stage_steps=[150000,150000]'
$R "${out[@]}" --detach map3_to_map4 "$b" sf_rl_transfer@0.12,dqn_finetune@0.08,dqn_fixfeature@0.08 $C 'run.stage_steps=[150000,300000]'
# from scratch on the new maps, the same budget as the transfer's new stage
$R "${out[@]}" --detach map2 "$b" sf_rl@0.08,dqn@0.06 $C run.steps_per_stage=150000
$R "${out[@]}" --detach map4 "$b" sf_rl@0.08,dqn@0.06 $C run.steps_per_stage=300000
