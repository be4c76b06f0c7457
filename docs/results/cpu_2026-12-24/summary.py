"""The sparse-maze runs of sfjax.analysis.goal_options, per setting over all its seed batches (--seed 0-3).

    python docs/results/cpu_2026-12-24/summary.py > docs/results/cpu_2026-12-24/summary.md

Final test successes per seed (of 50), their total, Welch's t of the per-seed successes against
uniform D_R, training arrivals in the last full window (32,000-40,000 env steps) summed over the
seeds, and, for SF-RL, R̂ = φᵀω on the retained goal states and the greedy Q at the test starts
(the mean over starts of the best action's value) per seed.
"""

import json
import math
import pathlib

HERE = pathlib.Path(__file__).resolve().parent
FILES = [
    "goal_samples_s0.json",
    "goal_samples_s1.json",
    "goal_transitions_s0.json",
    "goal_transitions_s1.json",
    "more_s2.json",
    "more_s3.json",
]  # the last two: uniform and both options from --seed 2 and 3
NAMES = {"goal_samples=0": "uniform", "goal_samples=8": "goal_samples=8"}  # the script's first CLI named them so

rows = {}
for f in FILES:
    d = json.load(open(HERE / f))
    for key, res in d["results"].items():
        r = rows.setdefault(NAMES.get(key, key), dict(succ=[], last=0, r_goal=[], q=[]))
        r["succ"] += res["successes"]
        r["last"] += sum(res["arrivals"]["32000-40000"])
        for diag in res.get("diagnosis", []):
            r["r_goal"].append(diag["r_hat_goal"])
            r["q"].append(max(diag["start_q"]))


def welch(a, b):
    ma, mb = sum(a) / len(a), sum(b) / len(b)
    va = sum((x - ma) ** 2 for x in a) / (len(a) - 1)
    vb = sum((x - mb) ** 2 for x in b) / (len(b) - 1)
    return (mb - ma) / math.sqrt(va / len(a) + vb / len(b))


fmt = lambda xs: ", ".join("-" if x is None else f"{x:.2f}" for x in xs)
print(
    "| setting | successes per seed | total | t vs uniform | arrivals 32k-40k | R̂ on goal states | best Q at the starts |"
)
print("|---|---|---|---|---|---|---|")
base = rows["uniform"]["succ"]
for name, r in rows.items():
    t = "" if name == "uniform" else f"{welch(base, r['succ']):+.1f}"
    print(
        f"| {name} | {', '.join(map(str, r['succ']))} | {sum(r['succ'])}/{50 * len(r['succ'])} | {t} | {r['last']} "
        f"| {fmt(r['r_goal'])} | {fmt(r['q'])} |"
    )

# The same runs' tables at every lattice pose (sfjax.analysis.q_table's PoseDiagnosis, in the
# poses_s*.json of goal_samples.py runs that wrote them): per setting, each value's mean over
# seeds, and its range.
POSE_FILES = sorted(HERE.glob("poses_s*.json"))
KEYS = ["rollout_reached", "false_goal_share", "q_bias", "q_error_mean", "psi_error_mean", "reward_model_error_mean"]
if POSE_FILES:
    per = {}
    for f in POSE_FILES:
        for key, res in json.load(open(f))["results"].items():
            per.setdefault(key, []).extend(res["poses"])
    print()
    print(f"At every lattice pose ({', '.join(f.name for f in POSE_FILES)}): mean over seeds [min, max]")
    print()
    print("| setting | seeds | " + " | ".join(KEYS) + " |")
    print("|---|---|" + "---|" * len(KEYS))
    for key, seeds in per.items():
        cells = []
        for k in KEYS:
            xs = [s[k] for s in seeds if s.get(k) is not None]
            cells.append(f"{sum(xs) / len(xs):+.3f} [{min(xs):+.2f}, {max(xs):+.2f}]" if xs else "")
        print(f"| {key} | {len(seeds)} | " + " | ".join(cells) + " |")
