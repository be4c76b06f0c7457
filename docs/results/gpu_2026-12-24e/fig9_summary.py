"""Fig. 9 (Map6) and its Map5 base from the four runs of this directory: the periodic test's success rate
per seed, and the first env step at which each seed (and the mean over seeds) reaches a success
rate of 0.8 and 0.9 and stays at or above it at every later test ("satisfactory": the paper gives
no number; see the RESULTS section). Run from the repository root:

    python docs/results/gpu_2026-12-24e/fig9_summary.py > docs/results/gpu_2026-12-24e/fig9_summary.md
"""

import json
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RUNS = {
    "SF-RL-Transfer": ["map5_to_map6_long/sf_rl_transfer", "map5_to_map6_long_s1/sf_rl_transfer"],
    "SF-RL from scratch": ["map6_long/sf_rl", "map6_long_s1/sf_rl"],
}
SHOW = (0, 20000, 40000, 60000, 80000, 100000, 150000, 200000, 250000, 300000)


def curves(run, stage):
    """{label: {env_steps: success_rate}} per vmapped seed of the run's stage, on its own map."""
    rows = [json.loads(line) for line in open(os.path.join(HERE, run, "metrics.jsonl"))]
    ev = [r for r in rows if r["event"] == "eval" and r["stage"] == stage and r["task"] == stage]
    acc = {}
    for r in ev:
        for i, sr in enumerate(r["success_rate"]):
            acc.setdefault(f"{os.path.dirname(run)}[{i}]", {})[r["env_steps"]] = sr
    return acc


def first_held(curve, level):
    """The first test step from which every later test is >= level (None: never)."""
    steps = sorted(curve)
    for j, st in enumerate(steps):
        if all(curve[s] >= level for s in steps[j:]):
            return st
    return None


def table(name, stage):
    print(f"\n### {name}, stage {stage}\n")
    seeds = {}
    for run in RUNS[name]:
        seeds.update(curves(run, stage))
    steps = sorted(set.intersection(*(set(c) for c in seeds.values())))
    mean = {st: float(np.mean([c[st] for c in seeds.values()])) for st in steps}
    cols = [s for s in SHOW if s in mean]
    print("| seed | " + " | ".join(f"{s // 1000}k" for s in cols) + " | held >= 0.8 from | held >= 0.9 from |")
    print("|---|" + "---|" * (len(cols) + 2))
    for label, c in list(seeds.items()) + [("mean of 6", mean)]:
        f8, f9 = first_held(c, 0.8), first_held(c, 0.9)
        print(
            f"| {label} | "
            + " | ".join(f"{c[s]:.2f}" for s in cols)
            + f" | {f8 if f8 is not None else '-'} | {f9 if f9 is not None else '-'} |"
        )


table("SF-RL-Transfer", 0)
table("SF-RL-Transfer", 1)
table("SF-RL from scratch", 0)
