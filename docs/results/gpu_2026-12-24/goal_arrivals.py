"""Training episodes that ended at the goal, per window of env steps and seed, from runs'
metrics.jsonl (stage 0, or ``--stage K``): whether the behaviour policy still reaches the goal as ε falls.

    python docs/results/gpu_2026-12-24/goal_arrivals.py > docs/results/gpu_2026-12-24/goal_arrivals.txt
    python docs/results/gpu_2026-12-24/goal_arrivals.py RUN_DIR ...   # other runs (relative to docs/results)
    python docs/results/gpu_2026-12-24/goal_arrivals.py --stage 1 RUN_DIR ...   # a transfer run's second stage

A chunk's ``episodes`` counts the episodes that ended in it and ``success_rate`` the fraction
of them that ended at the goal, per seed; their product summed over a window is its arrivals.
"""

import json
import math
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent  # docs/results
RUNS = [
    "gpu_2026-12-24/map4_600k/sf_rl",
    "gpu_2026-12-24/map4_600k/dqn",
    "gpu_2026-12-21/map4/sf_rl",
    "gpu_2026-12-21/map4/dqn",
    "gpu_2026-12-23c/map3_sr_s0/sf_rl",
    "gpu_2026-12-23c/map3_default_s12/sf_rl",
]
WINDOW = 40000


STAGE = 0
args = sys.argv[1:]
if args[:1] == ["--stage"]:
    STAGE, args = int(args[1]), args[2:]


def arrivals(path):
    acc = {}
    for line in open(path):
        r = json.loads(line)
        if r["event"] != "train" or r.get("stage", 0) != STAGE:
            continue
        b = (r["env_steps"] - 1) // WINDOW
        s = acc.setdefault(b, [0] * len(r["episodes"]))
        for i, (n, sr) in enumerate(zip(r["episodes"], r["success_rate"])):
            if n and sr is not None and not math.isnan(sr):
                s[i] += round(n * sr)
    return acc


for run in args or RUNS:
    acc = arrivals(ROOT / run / "metrics.jsonl")
    print(f"{run} (epsilon 1.0 -> 0.1 over 30k-130k steps)")
    for b, s in sorted(acc.items()):
        per = ", ".join(map(str, s)) if len(s) <= 3 else f"mean of {len(s)} seeds {sum(s) / len(s):.1f}"
        print(f"  {b * WINDOW // 1000:>3}k-{(b + 1) * WINDOW // 1000}k: {per}")
