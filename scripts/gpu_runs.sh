#!/usr/bin/env bash
# Several agents of one task at once on the GPU machine, for at most BUDGET seconds, resumably.
#
#   scripts/gpu_runs.sh TASK BUDGET_S AGENT[,AGENT...] [OVERRIDES...]
#
# Each agent is its own `python -m sfjax.train task=TASK agent=AGENT resume=auto OVERRIDES`
# process (the GPU's memory split between them; XLA compiles, which are CPU work, overlap the
# other's training), with its run dir multirun/gpu/TASK/AGENT and log multirun/gpu/TASK/AGENT.log.
# At BUDGET seconds `timeout` sends SIGTERM: the run writes a checkpoint after its current chunk
# and exits (status 3, sfjax.train.STOPPED_RC; `timeout` reports 124). The same command again continues every run
# from there (resume=auto), as long as the machine kept the files (a warm machine keeps git-ignored
# paths). Compiled programs go to .jaxcache/ (JAX's persistent cache), so a continued run does
# not compile again. What comes back: $OUT/TASK.tgz, the run dirs without checkpoints/ and tb/.
set -u
task=$1 budget=$2 agents=$3
shift 3
root=multirun/gpu/$task
mkdir -p "$root"
n=$(echo "$agents" | tr ',' '\n' | wc -l)
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-$(python3 -c "print(round(0.9 / $n, 2))")}
export JAX_COMPILATION_CACHE_DIR=$PWD/.jaxcache
pids=()
for agent in ${agents//,/ }; do
  echo "== $(date -u +%FT%TZ) start: task=$task agent=$agent $*" >> "$root/$agent.log"
  timeout -s TERM -k 120 "$budget" python -m sfjax.train task="$task" agent="$agent" resume=auto \
    log.progress=false "$@" hydra.run.dir="$root/$agent" >> "$root/$agent.log" 2>&1 &
  pids+=($!)
done
for i in "${!pids[@]}"; do
  wait "${pids[$i]}"
  echo "$task ${agents//,/ } [$i]: exit status $?" | tee -a "$root/status.txt"
done
if [ -n "${OUT:-}" ]; then
  tar czf "$OUT/$task.tgz" --exclude=checkpoints --exclude=tb -C multirun/gpu "$task"
fi
