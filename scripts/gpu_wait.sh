#!/usr/bin/env bash
# Wait for the runs of `scripts/gpu_runs.sh --detach ...`, then pack what has finished.
#
#   scripts/gpu_wait.sh SECONDS [NAME]
#
# Returns when no detached runner is left (exit status 0) or after SECONDS (exit status 1, runs
# still going: call it again in the next device command, at once, while the machine is warm);
# exit status 2 where no multirun/gpu exists (a fresh machine: the runs were lost with the old one).
# In the first two cases it prints every task's status.txt and the last line of every run's log, and with
# $OUT set packs multirun/gpu without checkpoints/ and tb/ into $OUT/NAME.tgz (default: runs).
# A runner is a marker multirun/gpu/running.<token> holding its pid (gpu_runs.sh writes it,
# removes it at its end); a marker whose process is gone, or still empty after 60 s, is stale.
set -u
limit=${1:?usage: scripts/gpu_wait.sh SECONDS [NAME]} name=${2:-runs}
if [ ! -d multirun/gpu ]; then  # e.g. a fresh machine after the warm one went back: the runs are gone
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
if [ -n "${OUT:-}" ]; then
  tar czf "$OUT/$name.tgz" --exclude=checkpoints --exclude=tb --exclude='running.*' -C multirun/gpu .
fi
[ "$left" -eq 0 ]
