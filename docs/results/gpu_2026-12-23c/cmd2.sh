# Command 2, issued as soon as command 1 returned (the detached runs live on while the machine is
# warm): wait for command 1's two Map3 runs and pack them.
. docs/results/gpu_2026-12-23c/env.sh
scripts/gpu_wait.sh 585 map3_sr
echo "== end at $SECONDS s"
