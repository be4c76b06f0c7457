"""Tables of this directory's runs (python docs/results/cpu_2026-12-24d/summary.py -> summary.md beside it).

DQN on Map4 (CPU, sfjax.analysis.surrogate), then two heads fitted on its frozen φ: SF-RL's own ω and ψ
(Eq. 7's reward term and Eq. 6, new, `refit`) and a new linear Q head by DQN's loss (`refit_q`).
Per seed: the final test (successes of 50), the share of lattice poses whose greedy action is
optimal, max Q by optimal steps to the goal against V*, and the fall (max Q at 2-3 steps less max Q
at 8 or more); then the means over the seeds, beside the SF-RL refits of ../cpu_2026-12-24c/.
"""

import json
import pathlib

HERE = pathlib.Path(__file__).parent
BANDS = ("1-1", "2-3", "4-7", "8-1000000")
RUNS = [
    ("both goal options (16 + 16)", ["map4_live_sf_on_dqn_phi_s0", "map4_live_sf_on_dqn_phi_s1"]),
    ("uniform draws", ["map4_live_sf_on_dqn_phi_uniform_s0"]),
]
KEYS = [
    ("DQN, trained", None),
    ("SF-RL's ω and ψ, new, on DQN's frozen φ", "refit"),
    ("a new linear head on DQN's frozen φ (DQN's loss)", "refit_q"),
]
# the CPU rows of ../cpu_2026-12-24c (SF-RL's own φ), for the comparison
EARLIER = [
    ("SF-RL, both goal options, trained", ["map4_live_refit_gs_gt_s0", "map4_live_refit_gs_gt_s1"], None),
    ("SF-RL, a new ψ by Eq. 6 on its own frozen φ", ["map4_live_fresh_gs_gt_s0"], "refit"),
    ("SF-RL, a new ψ by DQN's loss on its own frozen φ", ["map4_live_fresh_gs_gt_s0"], "refit_q"),
]


def load(path):
    (res,) = json.load(open(path))["results"].values()
    return res


def values(res):
    """[(successes, greedy_optimal, [max Q per band], [V* per band])] per seed."""
    acc = []
    for i, p in enumerate(res["poses"]):
        by = p["by_steps_to_goal"]
        acc.append(
            (
                res["successes"][i],
                p["greedy_optimal"],
                [by[b]["q_max_mean"] for b in BANDS],
                [by[b]["v_star_mean"] for b in BANDS],
            )
        )
    return acc


def mean_row(name, results):
    vals = [v for r in results for v in values(r)]
    n = len(vals)
    q = [sum(v[2][j] for v in vals) / n for j in range(len(BANDS))]
    fall = sum(v[2][1] - v[2][3] for v in vals) / n
    return (
        f"| {name} | {n} | {sum(v[0] for v in vals)}/{50 * n} | {sum(v[1] for v in vals) / n:.2f} | "
        + " / ".join(f"{x:+.2f}" for x in q)
        + f" | {fall:+.2f} |"
    )


def main():
    lines = [
        "# Map4 on the CPU: SF-RL's heads on DQN's features (2026-12-24, a 2-core CPU)",
        "",
        "Per seed (seed key 0's two seeds, then key 1's):",
        "",
        "| draws | setting | seed | final test | greedy action optimal | max Q at 1 / 2-3 / 4-7 / 8+ | V* | fall |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for draws, files in RUNS:
        for f in files:
            if not (HERE / f"{f}.json").exists():
                continue
            res = load(HERE / f"{f}.json")
            for name, key in KEYS:
                r = res if key is None else res[key]
                for i, (succ, opt, q, v) in enumerate(values(r)):
                    lines.append(
                        f"| {draws} | {name} | {f[-2:]}/{i} | {succ} | {opt:.2f} | "
                        + " / ".join(f"{x:+.2f}" for x in q)
                        + " | "
                        + " / ".join(f"{x:.2f}" for x in v)
                        + f" | {q[1] - q[3]:+.2f} |"
                    )
    lines += [
        "",
        "Means over the seeds (fall: max Q at 2-3 steps less max Q at 8 or more; V*'s is 0.92 - 0.36 = +0.56):",
        "",
        "| setting | seeds | final test | greedy action optimal | max Q at 1 / 2-3 / 4-7 / 8+ | fall |",
        "|---|---|---|---|---|---|",
    ]
    for draws, files in RUNS:
        have = [load(HERE / f"{f}.json") for f in files if (HERE / f"{f}.json").exists()]
        if not have:
            continue
        for name, key in KEYS:
            if key == "refit_q" or key is None:
                if draws != RUNS[0][0] and key is None:
                    name = f"{name} (the uniform run's DQN)"
                elif draws != RUNS[0][0]:
                    name = f"{name} (the uniform run's)"
            else:
                name = f"{name}, {draws}"
            lines.append(mean_row(name, [r if key is None else r[key] for r in have]))
    earlier = HERE.parent / "cpu_2026-12-24c"
    for name, files, key in EARLIER:
        rs = [load(earlier / f"{f}.json") for f in files]
        lines.append(mean_row(f"{name} (../cpu_2026-12-24c)", [r if key is None else r[key] for r in rs]))
    text = "\n".join(lines) + "\n"
    (HERE / "summary.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
