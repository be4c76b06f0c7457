# Command 2 (and 3), issued as soon as the one before returned: wait for the runs and pack them.
. docs/results/gpu_2026-12-24b/env.sh
scripts/gpu_wait.sh 585 map4_goal
echo "== end at $SECONDS s"
