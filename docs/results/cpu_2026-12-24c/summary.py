"""Tables of this directory's runs (python docs/results/cpu_2026-12-24c/summary.py -> summary.md beside it).

Per run, setting and seed (this directory's CPU runs, then gpu_2026-12-24c's on one H100): the final
test (successes of 50), the share of lattice poses whose greedy action is optimal, and max Q by optimal steps to the goal
(the mean over the poses of each band, sfjax.analysis.q_table's by_steps_to_goal) against V*; for
a run with --refit-psi, the same after ψ was refitted on the frozen φ and ω (refit: Eq. 6; refit_q:
DQN's loss on ψᵀω, into θ_ψ alone).
"""

import json
import pathlib

HERE = pathlib.Path(__file__).parent
BANDS = ("1-1", "2-3", "4-7", "8-1000000")


def row(name, seed, res, i):
    by = res["poses"][i]["by_steps_to_goal"]
    q = " / ".join(f"{by[b]['q_max_mean']:+.2f}" for b in BANDS)
    v = " / ".join(f"{by[b]['v_star_mean']:.2f}" for b in BANDS)
    return f"| {name} | {seed} | {res['successes'][i]} | {res['poses'][i]['greedy_optimal']:.2f} | {q} | {v} |"


def random_share(map_name="map4", gamma=0.99):
    """The share of poses a uniformly random action is optimal at: the mean over the lattice poses of
    (Q*'s best actions) / (all actions), for comparison with ``greedy_optimal``."""

    import numpy as np

    import sfjax
    from sfjax.analysis.q_table import true_values
    from sfjax.mazes import image_bank

    env = sfjax.make_env(map_name, image_size=16, obs="rgb")
    lay, cfg = env.layout, env.config
    v, q = true_values(lay, gamma, cfg.step_reward, cfg.goal_reward, cfg.collision_reward)
    cells = np.argwhere(image_bank.reachable_cells(lay))
    cells = cells[~np.all(cells == np.asarray(lay.goal), axis=1)]
    rc, h = np.repeat(cells, 4, axis=0), np.tile(np.arange(4), len(cells))
    vv, qq = v[rc[:, 0], rc[:, 1], h], q[rc[:, 0], rc[:, 1], h]
    qq = qq[np.isfinite(vv)]
    best = np.isclose(qq, qq.max(1, keepdims=True), atol=1e-6)
    return float(best.sum(1).mean() / qq.shape[1])


# RESULTS' table ("The value head refitted on frozen features"): its rows, each a mean over the seeds
# of the files named, after training ("trained") or after a refit ("refit", "refit_q")
GPU = "../gpu_2026-12-24c/"
MEANS = [
    ("one H100: DQN, trained", [GPU + "map4_dqn_refit"], "trained"),
    ("one H100: DQN, a new linear head on its frozen φ", [GPU + "map4_dqn_refit"], "refit_q"),
    ("one H100: SF-RL, both goal options, trained", [GPU + "map4_sf_gs_gt_refit"], "trained"),
    ("one H100: SF-RL, a new ψ by Eq. 6", [GPU + "map4_sf_gs_gt_refit"], "refit"),
    ("one H100: SF-RL, a new ψ by DQN's loss", [GPU + "map4_sf_gs_gt_refit"], "refit_q"),
    ("CPU: DQN, trained", ["map4_live_fresh_dqn_s0"], "trained"),
    ("CPU: DQN, a new linear head on its frozen φ", ["map4_live_fresh_dqn_s0"], "refit_q"),
    ("CPU: SF-RL, both goal options, trained", ["map4_live_refit_gs_gt_s0", "map4_live_refit_gs_gt_s1"], "trained"),
    ("CPU: SF-RL, its trained ψ refitted by Eq. 6", ["map4_live_refit_gs_gt_s0", "map4_live_refit_gs_gt_s1"], "refit"),
    (
        "CPU: SF-RL, its trained ψ refitted by DQN's loss",
        ["map4_live_refit_gs_gt_s0", "map4_live_refit_gs_gt_s1"],
        "refit_q",
    ),
    ("CPU: SF-RL, a new ψ by Eq. 6", ["map4_live_fresh_gs_gt_s0"], "refit"),
    ("CPU: SF-RL, a new ψ by DQN's loss", ["map4_live_fresh_gs_gt_s0"], "refit_q"),
    ("CPU: SF-RL, uniform draws, trained", ["map4_live_refit_sf_rl_s0"], "trained"),
    ("CPU: SF-RL, uniform draws, refitted by Eq. 6", ["map4_live_refit_sf_rl_s0"], "refit"),
    ("CPU: SF-RL, uniform draws, refitted by DQN's loss", ["map4_live_refit_sf_rl_s0"], "refit_q"),
]


def mean_rows():
    acc = [
        "| setting | seeds | final test | greedy action optimal | max Q at 1 / 2-3 / 4-7 / 8+ | fall (2-3 less 8+) |",
        "|---|---|---|---|---|---|",
    ]
    for name, files, key in MEANS:
        vals, wins, n = [], 0, 0
        for f in files:
            (res,) = json.load(open(HERE / f"{f}.json"))["results"].values()
            res = res if key == "trained" else res[key]
            for i, p in enumerate(res["poses"]):
                by = p["by_steps_to_goal"]
                vals.append([p["greedy_optimal"]] + [by[b]["q_max_mean"] for b in BANDS])
                wins, n = wins + res["successes"][i], n + 50
        m = [sum(col) / len(col) for col in zip(*vals)]
        q = " / ".join(f"{x:+.2f}" for x in m[1:])
        acc.append(f"| {name} | {len(vals)} | {wins}/{n} | {m[0]:.2f} | {q} | {m[2] - m[4]:+.2f} |")
    return acc


def main():
    lines = [
        "| run, setting | seed key, seed | final test (of 50) | greedy action optimal (share of poses) | max Q at 1 / 2-3 / 4-7 / 8+ steps from the goal | V* there |",
        "|---|---|---|---|---|---|",
    ]
    gpu = HERE.parent / "gpu_2026-12-24c"  # the same script at the GPU runs' size (one H100)
    for f in sorted(HERE.glob("*.json")) + sorted(gpu.glob("map4_*.json")):
        d = json.load(open(f))
        key = d["command"][0] if isinstance(d["command"], list) else d["command"]
        seed_key = key.split("--seed ")[1].split()[0] if "--seed " in key else "0"
        for name, res in d["results"].items():
            for i in range(len(res["successes"])):
                where = "H100 " if f.parent == gpu else ""
                lines.append(row(f"{where}{f.stem}: {name}", f"{seed_key}, {i}", res, i))
                for k in ("refit", "refit_q"):
                    if k in res:
                        how = ", fresh" if res[k].get("fresh") else ""
                        lines.append(
                            row(
                                f"{where}{f.stem}: {name}, {k} ({res[k]['updates']} updates of {res[k]['loss']}{how})",
                                f"{seed_key}, {i}",
                                res[k],
                                i,
                            )
                        )
    lines += [""] + mean_rows()
    lines.append(f"\nA uniformly random action is optimal at {random_share():.2f} of Map4's poses (γ = 0.99).")
    text = "\n".join(lines) + "\n"
    (HERE / "summary.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
