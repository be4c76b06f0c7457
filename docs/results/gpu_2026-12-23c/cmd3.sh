# Command 3, where the device time left allows: the +sr form on Map3 seeds 12-23, the GPU to
# itself (the compilation cache of command 1 holds its programs), for a paired comparison
# against the default's seeds 12-23 of command 1.
. docs/results/gpu_2026-12-23c/env.sh
GPU_RUNS_TAG=sr_s12 scripts/gpu_runs.sh --detach map3 ${BUDGET:-560} sf_rl@0.9 $O12 seed=12 $SR
scripts/gpu_wait.sh $((590 - SECONDS)) map3_sr_s12
echo "== end at $SECONDS s"
