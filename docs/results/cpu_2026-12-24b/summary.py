"""summary.md from this folder's sfjax.analysis.surrogate JSON files: one row per (env, setting), the
runs of one setting from several --seed values merged.

    python docs/results/cpu_2026-12-24b/summary.py
"""

import json
import pathlib

import numpy as np

HERE = pathlib.Path(__file__).parent
WINDOWS = ((30000, 60000), (60000, 100000), (100000, 150000))
ARRIVALS = ((0, 40000), (40000, 80000), (80000, 100000), (100000, 140000))
BANDS = ("1-1", "2-3", "4-7", "8-1000000")
POSE_KEYS = (
    "q_bias",
    "r_hat_mean",
    "false_goal_share",
    "q_stand_fixed_point_rms",
    "q_error_mean",
    "psi_error_mean",
    "reward_model_error_mean",
)


def fmt(xs, spec="+.3f"):
    xs = [x for x in xs if x is not None]
    return format(float(np.mean(xs)), spec) if xs else ""


def main():
    groups, steps_of = {}, {}
    for f in sorted(HERE.glob("*.json")):
        d = json.loads(f.read_text())
        env = "live MJX" if d["image_bank"] == 0 else f"bank of {d['image_bank']}"
        env += f", {d['steps'] // 1000}k steps"
        env += "".join(f", {k}={v}" for k, v in d.get("env", {}).items())
        for name, r in d["results"].items():
            groups.setdefault((env, name), []).append((f.name, r))
            steps_of[(env, name)] = d["steps"]
    head = (
        "| env | setting | seeds | final successes (of 50 a seed) | mean periodic success "
        + " / ".join(f"{a // 1000}k-{b // 1000}k" for a, b in WINDOWS)
        + " | training arrivals a seed "
        + " / ".join(f"{a // 1000}k-{b // 1000}k" for a, b in ARRIVALS)
        + " | max Q at 1 / 2-3 / 4-7 / 8+ steps from the goal (V* 1.00 / 0.92 / 0.77 / 0.36) | R̂ on goal arrivals | "
        + " | ".join(POSE_KEYS)
        + " | files |"
    )
    rows = [head, "|" + "---|" * (9 + len(POSE_KEYS))]  # the windows past a run's steps stay empty
    for (env, name), runs in groups.items():
        succ = [s for _, r in runs for s in r["successes"]]
        curve = [c for _, r in runs for c in r["curve"]]
        steps = steps_of[(env, name)]
        per = lambda lo, hi: (
            fmt([np.mean(c["success_rate"]) for c in curve if lo < c["env_steps"] <= hi], ".3f") if lo < steps else ""
        )
        arr = []
        for lo, hi in ARRIVALS:
            if lo >= steps:
                arr.append("")
                continue
            tot = sum(
                sum(v)
                for _, r in runs
                for k, v in r["arrivals"].items()
                if lo <= int(k.split("-")[0]) and int(k.split("-")[1]) <= hi
            )
            arr.append(f"{tot / len(succ):.1f}")
        poses = [p for _, r in runs for p in r["poses"]]
        bands = " / ".join(
            fmt([p["by_steps_to_goal"][b]["q_max_mean"] for p in poses if "by_steps_to_goal" in p], "+.2f") or "-"
            for b in BANDS
        )
        n_bands = sum("by_steps_to_goal" in p for p in poses)
        r_goal = fmt([d.get("r_hat_goal") for _, r in runs for d in r.get("diagnosis", [])], "+.2f")
        pose = " | ".join(fmt([p.get(k) for p in poses]) for k in POSE_KEYS)
        rows.append(
            f"| {env} | {name} | {len(succ)} | {', '.join(map(str, succ))} ({sum(succ)}/{50 * len(succ)}) | "
            + " / ".join(per(a, b) for a, b in WINDOWS)
            + " | "
            + " / ".join(arr)
            + f" | {bands}"
            + (f" ({n_bands} seeds)" if n_bands else "")
            + f" | {r_goal or '-'} | {pose} | "
            + ", ".join(fn for fn, _ in runs)
            + " |"
        )
    text = (
        "Map4 at 16 x 16 RGB with the tiny network, the GPU runs' schedule (sfjax.analysis.surrogate). "
        "Pose columns: means over seeds of sfjax.analysis.q_table's table at every lattice pose "
        "(the live runs skip its rollouts: --pose-horizon 0). Arrivals: training episodes that "
        "ended at the goal, per seed.\n\n" + "\n".join(rows) + "\n"
    )
    (HERE / "summary.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
