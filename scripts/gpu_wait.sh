#!/usr/bin/env bash
# Wait for the runs of `scripts/gpu_runs.sh --detach ...`, then pack what has finished.
#
#   scripts/gpu_wait.sh [--out DIR] SECONDS [NAME]
#
# Returns when no detached runner is left (exit status 0) or after SECONDS (exit status 1, runs
# still going: call it again later); exit status 2 where no multirun/gpu exists (nothing was
# started on this machine). In the first two cases it prints every task's status.txt and the last
# line of every run's log, and with --out packs multirun/gpu without checkpoints/, tb/ and
# policy/ (the policy exports: tens of MB a seed) into DIR/NAME.tgz (default NAME: runs).
# A runner is a marker multirun/gpu/running.<token> holding its pid (gpu_runs.sh writes it,
# removes it at its end); a marker whose process is gone, or still empty after 60 s, is stale.
set -u
out=
if [ "${1:-}" = "--out" ]; then out=$(realpath -m "$2"); shift 2; fi
limit=${1:?usage: scripts/gpu_wait.sh SECONDS [NAME]} name=${2:-runs}
if [ ! -d multirun/gpu ]; then  # e.g. a fresh machine: the runs were started elsewhere
  echo "gpu_wait: no multirun/gpu in $PWD: nothing was started here" >&2
  exit 2
fi

running() {
  local n=0 f pid
  for f in multirun/gpu/running.*; do
    [ -e "$f" ] || continue
    pid=$(cat "$f" 2>/dev/null)
    if [ -n "$pid" ] && ! kill -0 "$pid" 2>/dev/null; then rm -f "$f"; continue; fi
    if [ -z "$pid" ] && [ $(( $(date +%s) - $(stat -c %Y "$f") )) -gt 60 ]; then rm -f "$f"; continue; fi
    n=$((n + 1))
  done
  echo $n
}

start=$SECONDS
while [ "$(running)" -gt 0 ] && (( SECONDS - start < limit )); do sleep 2; done
left=$(running)
echo "gpu_wait: $left runner(s) still going after $((SECONDS - start)) s"
cat multirun/gpu/*/status.txt 2>/dev/null
for f in multirun/gpu/*/*.log; do [ -e "$f" ] && echo "$f: $(tail -n 1 "$f")"; done
if [ -n "$out" ]; then
  mkdir -p "$out"
  tar czf "$out/$name.tgz" --exclude=checkpoints --exclude=tb --exclude=policy --exclude='running.*' -C multirun/gpu .
fi
[ "$left" -eq 0 ]
