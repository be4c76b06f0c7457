#!/usr/bin/env bash
# Several runs at once on the GPU machine, for at most BUDGET seconds, resumably.
#
#   scripts/gpu_runs.sh TASK BUDGET_S AGENT[,AGENT...] [OVERRIDES...]
#   scripts/gpu_runs.sh TASK BUDGET_S AGENT,OTHER_TASK:AGENT,... [OVERRIDES...]
#   scripts/gpu_runs.sh TASK BUDGET_S AGENT@0.17,OTHER_TASK:AGENT@0.26,... [OVERRIDES...]
#
# Each entry is its own `python -m sfjax.train task=TASK agent=AGENT resume=auto OVERRIDES`
# process (an entry TASK2:AGENT runs task TASK2 instead of TASK; AGENT@F gives that process the
# fraction F of the GPU's memory, XLA_PYTHON_CLIENT_MEM_FRACTION, where runs need unequal shares:
# a transfer run's replay holds one slot per task, the supervised learner's labelled set is one
# 7.9 GB array; by default 0.9 / entries), all on the one GPU (XLA compiles, which are CPU work,
# overlap the others' training), each with its run dir multirun/gpu/TASK/AGENT and log
# multirun/gpu/TASK/AGENT.log. At BUDGET seconds `timeout` sends SIGTERM: the run writes a
# checkpoint after its current chunk and exits (status 3); the same command again continues every
# run from there (resume=auto). Compiled programs go to .jaxcache/ (JAX's persistent cache), so a
# continued run does not compile again. GPU_RUNS_TAG=T puts this invocation's runs under
# multirun/gpu/TASK_T/AGENT: two invocations of the same task and agent with other overrides side
# by side. With SFJAX_POSE=1 every finished run also gets `python -m sfjax.pose RUN_DIR
# $SFJAX_POSE_ARGS` (Fig. 7). $PYTHON (default: python, else python3) runs them.
#
#   --out DIR      (first argument) at the end, pack each task's run dirs without checkpoints/,
#                  tb/ and policy/ (the policy exports: tens of MB a seed) into DIR/TASK.tgz
#   --detach       (first argument, after --out) return at once and leave the runs going in a new
#                  process group of its own (setsid); scripts/gpu_wait.sh waits for them and packs them.
set -u
out=
if [ "${1:-}" = "--out" ]; then out=$(realpath -m "$2"); shift 2; fi
if [ "${1:-}" = "--detach" ]; then
  shift
  command -v setsid >/dev/null || { echo "gpu_runs: --detach needs setsid (util-linux)" >&2; exit 2; }
  mkdir -p multirun/gpu
  token=$(date +%s%N)
  : > "multirun/gpu/running.$token"  # made before the runner starts: gpu_wait.sh never misses it
  GPU_RUNS_TOKEN=$token setsid -f bash "$0" ${out:+--out "$out"} "$@" > "multirun/gpu/detached.$token.log" 2>&1 < /dev/null
  echo "gpu_runs: detached, log multirun/gpu/detached.$token.log; scripts/gpu_wait.sh waits for it"
  exit 0
fi
if [ -n "${GPU_RUNS_TOKEN:-}" ]; then  # the detached runner: its pid in the marker, removed at its end
  marker=multirun/gpu/running.$GPU_RUNS_TOKEN
  echo $$ > "$marker"
  trap 'rm -f "$marker"' EXIT
fi
py=${PYTHON:-$(command -v python || command -v python3)}
task0=$1 budget=$2 entries=$3
shift 3
n=$(echo "$entries" | tr ',' '\n' | wc -l)
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-$("$py" -c "print(round(0.9 / $n, 2))")}
export JAX_COMPILATION_CACHE_DIR=$PWD/.jaxcache
pids=() names=() tasks=()
for entry in ${entries//,/ }; do
  frac=$XLA_PYTHON_CLIENT_MEM_FRACTION
  if [[ $entry == *@* ]]; then frac=${entry##*@} entry=${entry%@*}; fi
  if [[ $entry == *:* ]]; then task=${entry%%:*} agent=${entry#*:}; else task=$task0 agent=$entry; fi
  dir=$task${GPU_RUNS_TAG:+_$GPU_RUNS_TAG}
  root=multirun/gpu/$dir
  mkdir -p "$root"
  echo "== $(date -u +%FT%TZ) start: task=$task agent=$agent mem_fraction=$frac $*" >> "$root/$agent.log"
  XLA_PYTHON_CLIENT_MEM_FRACTION=$frac timeout -s TERM -k 120 "$budget" "$py" -m sfjax.train task="$task" agent="$agent" resume=auto \
    log.progress=false "$@" hydra.run.dir="$root/$agent" >> "$root/$agent.log" 2>&1 &
  pids+=($!) names+=("$dir/$agent")
  [[ " ${tasks[*]-} " == *" $dir "* ]] || tasks+=("$dir")
done
for i in "${!pids[@]}"; do
  wait "${pids[$i]}"
  rc=$?
  echo "${names[$i]}: exit status $rc" | tee -a "multirun/gpu/${names[$i]%%/*}/status.txt"
done
if [ -n "${SFJAX_POSE:-}" ]; then  # Fig. 7 on every finished run, here where its checkpoints are
  for name in "${names[@]}"; do
    d=multirun/gpu/$name
    if [ -f "$d/results.json" ]; then
      "$py" -m sfjax.pose "$d" ${SFJAX_POSE_ARGS:-} >> "$d.pose.log" 2>&1
      echo "$name: pose analysis exit status $?" | tee -a "multirun/gpu/${name%%/*}/status.txt"
    fi
  done
fi
if [ -n "$out" ]; then
  mkdir -p "$out"
  for task in "${tasks[@]}"; do
    tar czf "$out/$task.tgz" --exclude=checkpoints --exclude=tb --exclude=policy -C multirun/gpu "$task"
  done
fi
