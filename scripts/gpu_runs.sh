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
# With SFJAX_POSE=1 every finished run also gets `python -m sfjax.pose RUN_DIR $SFJAX_POSE_ARGS`
# (Fig. 7: pose.json and pose.png in the run dir, so they come back in the tgz).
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
if [ -n "${SFJAX_POSE:-}" ]; then  # Fig. 7 on every finished run, here where its checkpoints are
  for agent in ${agents//,/ }; do
    if [ -f "$root/$agent/results.json" ]; then
      python -m sfjax.pose "$root/$agent" $SFJAX_POSE_ARGS >> "$root/$agent.pose.log" 2>&1
      echo "$task $agent: pose analysis exit status $?" | tee -a "$root/status.txt"
    fi
  done
fi
if [ -n "${OUT:-}" ]; then
  tar czf "$OUT/$task.tgz" --exclude=checkpoints --exclude=tb -C multirun/gpu "$task"
fi
