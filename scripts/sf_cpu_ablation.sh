#!/usr/bin/env bash
# SF-RL's learning form on the CPU surrogate of Map4 (sfjax.analysis.surrogate: the live MJX env at
# 16 x 16, the tests' tiny network, the GPU runs' schedule with the target copied every 1,000
# updates), each of its changes taken back alone; 8 seeds a cell as 4 programs of 2 vmapped seeds
# (seed keys 0-3, the pairs of the paper form's and DQN's published cells,
# docs/results/cpu_2026-12-24b). One run after another (nice 19: it takes the CPU's idle time).
#   scripts/sf_cpu_ablation.sh OUT_DIR [CELL...]      CELL: learn, t5000, no_q, psi_target, no_norm, recon1
#   scripts/sf_cpu_ablation.sh --table OUT_DIR        each cell's final successes and greedy Q by steps to the goal
set -u
if [ "${1:-}" = "--table" ]; then
  exec python - "${2:?usage: scripts/sf_cpu_ablation.sh --table OUT_DIR}" <<'PY'
import glob, json, sys

import numpy as np

from sfjax.report import mean_ci, welch

cells = {}
for f in sorted(glob.glob(sys.argv[1] + "/map4_live_*_s*.json")):
    cell = f.split("map4_live_")[1].rsplit("_s", 1)[0]
    (res,) = json.load(open(f))["results"].values()
    cells.setdefault(cell, []).append(res)
bins = ("1-1", "2-3", "4-7", "8-1000000")
# the fall of greedy Q from one step to 8+ steps from the goal, per seed (V*: 1.00 -> 0.36, a fall of 0.64)
fall = lambda rs: [p["by_steps_to_goal"][bins[0]]["q_max_mean"] - p["by_steps_to_goal"][bins[-1]]["q_max_mean"] for r in rs for p in r["poses"]]
ref = fall(cells["learn"]) if "learn" in cells else None
print("| cell | seeds | final successes | greedy Q max by steps to the goal: 1, 2-3, 4-7, 8+ (mean [min, max] over seeds) "
      "| Q's fall from 1 to 8+ steps, mean [95% CI] | t (p) vs learn |")
print("|---|---|---|---|---|---|")
for cell, rs in cells.items():
    succ = sum((r["successes"] for r in rs), [])
    q = [[p["by_steps_to_goal"][b]["q_max_mean"] for r in rs for p in r["poses"]] for b in bins]
    qs = "; ".join(f"{np.mean(v):+.2f} [{min(v):+.2f}, {max(v):+.2f}]" for v in q)
    mu, lo, hi = mean_ci(fall(rs))
    ci = f"{mu:+.2f}" + (f" [{lo:+.2f}, {hi:+.2f}]" if np.isfinite(lo) else "")
    w = welch(fall(rs), ref) if ref is not None and cell != "learn" else None
    tp = "-" if w is None else f"{w[0]:+.1f} ({w[1]:.2g})"
    print(f"| {cell} | {len(succ)} | {', '.join(map(str, succ))} | {qs} | {ci} | {tp} |")
PY
fi
out=${1:?usage: scripts/sf_cpu_ablation.sh OUT_DIR [CELL...]}
shift
mkdir -p "$out"
L="kind=sf_rl+sf_target=full+phi_norm=l2+sf_q_weight=10+recon_weight=0.1"
declare -A V=(
  [learn]=$L
  [t5000]=$L+target_update_every=5000
  [no_q]=kind=sf_rl+sf_target=full+phi_norm=l2+sf_q_weight=0+recon_weight=0.1
  [psi_target]=kind=sf_rl+sf_target=psi+phi_norm=l2+sf_q_weight=10+recon_weight=0.1
  [no_norm]=kind=sf_rl+sf_target=full+phi_norm=none+sf_q_weight=10+recon_weight=0.1
  [recon1]=kind=sf_rl+sf_target=full+phi_norm=l2+sf_q_weight=10+recon_weight=1.0
)
cells=("$@")
[ ${#cells[@]} -gt 0 ] || cells=(learn t5000 no_q psi_target no_norm recon1)
export JAX_PLATFORMS=cpu
for c in "${cells[@]}"; do
  for k in 0 1 2 3; do
    f=$out/map4_live_${c}_s$k.json
    [ -f "$f" ] && continue
    nice -n 19 python -m sfjax.analysis.surrogate --image-bank 0 --pose-horizon 0 --steps 100000 --seeds 2 --seed $k \
      --variants "${V[$c]}" --out "$f" > "$out/map4_live_${c}_s$k.log" 2>&1 || echo "$c s$k: exit status $?"
  done
done
