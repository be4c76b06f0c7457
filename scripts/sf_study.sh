#!/usr/bin/env bash
# SF-RL's learning form at paper size on one GPU: the runs behind docs/RESULTS.md, "SF-RL that
# learns" (2026-12-25). Every run: 3 vmapped seeds (seed=0), 80 envs, preset=gpu_fast, the
# published protocol otherwise (the target copied every 5,000 updates, the config default then; 50-start final tests from run.test_seed).
#   scripts/sf_study.sh BUDGET_S     start them all detached (scripts/gpu_runs.sh --detach)
# then scripts/gpu_wait.sh waits for them; the run dirs are under multirun/gpu/.
set -eu
b=${1:?usage: scripts/sf_study.sh BUDGET_S}
C="preset=gpu_fast log.tensorboard=false run.num_envs=80 run.num_seeds=3 seed=0 agent.target_update_every=5000"
R=scripts/gpu_runs.sh
# transfer in the learning form (the old task's test by Eq. 8 and Eq. 9 both)
GPU_RUNS_TAG=sf $R --detach map1_to_map2 "$b" sf_rl_transfer@0.12 $C 'run.stage_steps=[300000,300000]'
GPU_RUNS_TAG=sf $R --detach map3_to_map4 "$b" sf_rl_transfer@0.12 $C 'run.stage_steps=[150000,480000]'
# Map4 from scratch: the learning form against DQN, same budget
GPU_RUNS_TAG=sf $R --detach map4 "$b" sf_rl@0.07,dqn@0.06 $C run.steps_per_stage=480000
# Map2 from scratch, 150,000 steps: the learning form, each of its four changes removed, the paper, DQN
M="$C run.steps_per_stage=150000"
GPU_RUNS_TAG=abl $R --detach map2 "$b" sf_rl@0.07,sf_rl_paper@0.07,dqn@0.06 $M
GPU_RUNS_TAG=abl_psi_target $R --detach map2 "$b" sf_rl@0.07 $M agent.sf_target=psi
GPU_RUNS_TAG=abl_no_norm $R --detach map2 "$b" sf_rl@0.07 $M agent.phi_norm=none
GPU_RUNS_TAG=abl_no_q $R --detach map2 "$b" sf_rl@0.07 $M agent.sf_q_weight=0
GPU_RUNS_TAG=abl_recon1 $R --detach map2 "$b" sf_rl@0.07 $M agent.recon_weight=1.0
