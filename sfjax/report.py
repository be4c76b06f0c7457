"""Results of runs and sweeps: Table 1 rows (``results.json``) and Fig. 4-style learning curves.

Everything here is derived from a run's ``metrics.jsonl`` (see ``sfjax.runlog``), so it can be
rebuilt at any time::

    python -m sfjax.report runs/map3_to_map4/sf_rl_transfer/seed3     # results.json + curves_*.png
    python -m sfjax.report multirun/table1                              # every run below, plus
                                                                      # table1.md, fig4_<map>.png and
                                                                      # steps_to_astar.{md,json}
    python -m sfjax.report --table1 docs/results/table1.json ROOT...    # only the rows of all the
                                                                      # ROOTs, in one file (+ .md)
    python -m sfjax.report --fig4 OUT_DIR ROOT...                         # fig4_<map>.png and
                                                                      # steps_to_astar.{md,json} of all
                                                                      # the ROOTs' runs, in OUT_DIR
    python -m sfjax.report --compare RUN_DIR RUN_DIR... [--stage 0] [--at 60000,120000]
                                    # runs that differ in their config, against the first: a table
                                    # ('A + B': runs A and B, other seeds of one config, as one row)

``results.json`` is a list of Table 1 rows::

    {"test_map": "map3", "pretrain_map": "map3", "transfer_map": "map4" | null, "method": "sf_rl_transfer",
     "seed": 3, "successes": 50, "episodes": 50, "reward_mean": 0.44, "reward_std": 0.42,
     "steps_mean": 13.8, "steps_std": 8.7}

with ``method`` in ``METHODS`` (``astar`` rows: the A* planner with the true model, over the same
test starts, ``rollout.evaluate(env, rollout.astar_policy(env), PRNGKey(run.test_seed))``).
A row is written at the end of every stage k for every task i <= k the agent still holds:
"Map1 / -" is the end of stage 0, "Map1 / Map2" a test on Map1 after the transfer to Map2.
Agents without transfer (``agent.transfer=none``) start every stage from scratch, so their row
for stage k is "Map_k / -" and tests only Map_k.
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
from collections import defaultdict
from typing import Iterable, Sequence

import numpy as np

from sfjax import media, members as member_lib, runlog
from sfjax.agent.config import is_sf_rl_paper

TABLE1_KEYS = (
    "test_map",
    "pretrain_map",
    "transfer_map",
    "method",
    "seed",
    "successes",
    "episodes",
    "reward_mean",
    "reward_std",
    "steps_mean",
    "steps_std",
)
METHODS = (
    "astar",
    "supervised",
    "dqn",
    "dqn_finetune",
    "dqn_fixfeature",
    "sf_rl",
    "sf_rl_transfer",
    "sf_rl_paper",
    "sf_rl_transfer_paper",
)
_METHOD = {
    ("sf_rl", "none"): "sf_rl",
    ("sf_rl", "sf_transfer"): "sf_rl_transfer",
    ("sf_rl", "omega"): "sf_rl_transfer_omega",  # not in the paper's Table 1: SF transfer variants
    ("sf_rl", "omega_psi"): "sf_rl_transfer_omega_psi",
    ("dqn", "none"): "dqn",
    ("dqn", "finetune"): "dqn_finetune",
    ("dqn", "fix_features"): "dqn_fixfeature",
    ("supervised", "none"): "supervised",
    ("supervised", "finetune"): "supervised_finetune",
}
RESULTS = "results.json"


def method_name(kind: str, transfer: str, agent: dict | None = None) -> str:
    """The Table 1 method of an agent (``AgentConfig.kind``, ``AgentConfig.transfer``); an SF-RL
    agent in the paper's form (``agent``'s fields, ``config.is_sf_rl_paper``) gets ``_paper``."""
    name = _METHOD.get((kind, transfer), f"{kind}_{transfer}")
    if kind == "sf_rl" and agent is not None and is_sf_rl_paper(agent):
        name += "_paper"
    return name


# A sweep's members (sfjax.members): the member's index and its point, {"agent.lr": 1e-05}; only a
# sweep's rows have them.
MEMBER_KEYS = ("member", "hparams")


def table1(row: dict) -> dict:
    """A final_test / astar metrics row reduced to exactly ``TABLE1_KEYS`` (and a sweep member's
    ``MEMBER_KEYS``)."""
    return {**{k: row.get(k) for k in TABLE1_KEYS}, **{k: row[k] for k in MEMBER_KEYS if k in row}}


def method_of(row: dict) -> str:
    """A row's method, with a sweep member's point: ``sf_rl [agent.lr=1e-05]``."""
    point = member_lib.label(row.get("hparams"))
    return f"{row['method']} [{point}]" if point else row["method"]


def member_labels(cfg: dict) -> list[tuple[int, str]]:
    """(seed, point label) of every member of a run's config (``sweep``); [] for a run without one."""
    sweep = ((cfg.get("sweep") or {}).get("agent")) or {}
    if not any(v is not None for v in sweep.values()):
        return []
    run = cfg.get("run") or {}
    return [
        (m.seed, member_lib.label(m.hparams))
        for m in member_lib.expand(sweep, int(run.get("seed", 0)), int(run.get("num_seeds", 1)))
    ]


def results(rows: Iterable[dict]) -> list[dict]:
    """The Table 1 rows of one run, in order: one A* row per tested map, then every final test."""
    out, seen_astar = [], set()
    for r in rows:
        if r.get("event") == "astar":
            if r["test_map"] in seen_astar:
                continue
            seen_astar.add(r["test_map"])
            out.append(table1(r))
        elif r.get("event") == "final_test":  # a failed member's (non-finite, masked) says so
            out.append({**table1(r), **({"status": r["status"]} if "status" in r else {})})
    return out


def other_eq_results(rows: Iterable[dict]) -> list[dict]:
    """SF-RL old-task tests with the other test-time equation (event 'final_test_other_eq'):
    Table 1 rows with the method named ``<method> (Eq. 8)`` / ``(Eq. 9)``."""
    return [
        {**table1(r), "method": f"{r['method']} (Eq. {r['old_task_eq']})"}
        for r in rows
        if r.get("event") == "final_test_other_eq"
    ]


def eps_results(rows: Iterable[dict]) -> list[dict]:
    """The final tests again at run.final_test_eps (event 'final_test_eps'): Table 1 rows with the
    method named ``<method> (ε = <ε>)`` (and its old-task equation where it has one)."""
    return [
        {
            **table1(r),
            "method": f"{r['method']} (ε = {r['eps_eval']:g}"
            + (f", Eq. {r['old_task_eq']})" if r.get("old_task_eq") and r["test_map"] != r["map"] else ")"),
        }
        for r in rows
        if r.get("event") == "final_test_eps"
    ]


def _more_tests_markdown(other_eq: Sequence[dict], eps: Sequence[dict]) -> str:
    """table1.md's tables under Table 1: the other test-time equation's rows, the ε rows."""
    out = ""
    if other_eq:
        out += (
            "\nSF-RL old tasks with the other test-time equation (the table above uses "
            "agent.old_task_eq; Eq. 8: live heads, Eq. 9: preserved heads):\n\n" + table1_markdown(other_eq)
        )
    if eps:
        out += (
            "\nThe same final tests ε-greedy at run.final_test_eps (the table above: agent.eps_eval) where a "
            "greedy policy that loops in place fails for the whole step limit:\n\n" + table1_markdown(eps)
        )
    return out


def write_results(run_dir: str | os.PathLike, rows: Sequence[dict]) -> str:
    path = os.path.join(run_dir, RESULTS)
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(results(rows), f, indent=1)
        f.write("\n")
    os.replace(tmp, path)
    return path


# ---- learning curves ------------------------------------------------------------------------


def pooled(means, stds) -> tuple[float, float]:
    """Mean and std over all episodes of several equal-size groups (vmapped seeds, runs)."""
    m = np.atleast_1d(np.asarray(means, float))
    s = np.atleast_1d(np.asarray(stds if stds is not None else np.zeros_like(m), float))
    mu = float(m.mean())
    return mu, float(math.sqrt(max(0.0, float(np.mean(s**2 + (m - mu) ** 2)))))


def _num(v):
    return v if v is not None else float("nan")


# ---- statistics over seeds ------------------------------------------------------------------

CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 9999
BOOTSTRAP_SEED = 0


def mean_ci(values, confidence: float = CONFIDENCE, seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float]:
    """(mean, low, high) of ``values``, one per seed (None and NaN left out): the mean over seeds
    and its percentile bootstrap interval over seeds (``scipy.stats.bootstrap``, 9999 resamples
    drawn from ``numpy.random.default_rng(seed)``, so the same values give the same interval).
    With fewer than two values, no interval: low and high are NaN (and the mean too with none)."""
    v = np.asarray([x for x in values if x is not None], float)
    v = v[np.isfinite(v)]
    nan = float("nan")
    if len(v) < 2:
        return (float(v[0]) if len(v) else nan), nan, nan
    from scipy import stats

    ci = stats.bootstrap(
        (v,),
        np.mean,
        n_resamples=BOOTSTRAP_RESAMPLES,
        confidence_level=confidence,
        method="percentile",
        rng=np.random.default_rng(seed),
    ).confidence_interval
    return float(v.mean()), float(ci.low), float(ci.high)


def seed_band(per_step, bounds: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, low, high) arrays of a learning curve from ``per_step``, one sequence of per-seed
    values per test step: ``mean_ci`` at every step, the interval clipped to ``bounds`` (the
    reachable (lowest, highest) test reward, ``reward_bounds``) where given."""
    stats = [mean_ci(v) for v in per_step]
    m, lo, hi = (np.array([x[i] for x in stats], float) for i in range(3))
    if bounds is not None:
        lo, hi = np.clip(lo, *bounds), np.clip(hi, *bounds)
    return m, lo, hi


def reward_bounds(env_config) -> tuple[float, float]:
    """(lowest, highest) return one episode can have under ``env_config`` (an ``EnvConfig``), so
    the lowest and highest average test reward: an episode ends at the goal or after
    ``step_limit`` steps; a step earns ``step_reward`` (``goal_reward`` on reaching the goal) plus
    ``collision_reward`` where the robot collides. The return is linear in the episode's length,
    so its extremes are at one step or at the limit. The defaults: (-200 = 200 x (-0.04 - 0.96), +1)."""
    n, step, goal = env_config.step_limit, env_config.step_reward, env_config.goal_reward
    hits = (min(env_config.collision_reward, 0.0), max(env_config.collision_reward, 0.0))
    ends = [(n * (step + c), goal + c, (n - 1) * (step + c) + goal + c) for c in hits]
    return min(ends[0]), max(ends[1])


def stage_env_configs(cfg: dict) -> dict:
    """{map: EnvConfig} of every stage of a run from its config.yaml (``load_run``): the map's
    layout header, then task.env_overrides, task.stage_env_overrides[k] and the env group's set
    keys, as ``sfjax.cli.compose`` builds them; {} for a config this cannot read (an old run's)."""
    from sfjax.mazes import env as env_lib, layout as layout_lib

    task, env = cfg.get("task") or {}, cfg.get("env") or {}
    stages = task.get("stages") or []
    per_stage = task.get("stage_env_overrides") or [None] * len(stages)
    top = {k: v for k, v in env.items() if v is not None}
    out = {}
    try:
        for k, s in enumerate(stages):
            lay = layout_lib.load(s)
            out[lay.name] = env_lib.make_config(
                lay, **{**(task.get("env_overrides") or {}), **(per_stage[k] or {}), **top}
            )
    except (OSError, ValueError, TypeError, IndexError):
        return {}
    return out


def reward_bounds_by_map(cfgs: Iterable[dict]) -> dict:
    """{map: (lowest, highest)} test reward over the stages of these runs' configs (the widest
    where runs set other step limits or rewards on one map)."""
    out = {}
    for cfg in cfgs:
        for m, ec in stage_env_configs(cfg).items():
            lo, hi = reward_bounds(ec)
            out[m] = (min(lo, out[m][0]), max(hi, out[m][1])) if m in out else (lo, hi)
    return out


EVAL_COLUMNS = (
    "stage",
    "map",
    "task",
    "task_map",
    "env_steps",
    "seed_index",
    "reward_mean",
    "reward_std",
    "success_rate",
)


def eval_frame(rows: Iterable[dict]):
    """The periodic tests (event 'eval') of a run's rows as a pandas DataFrame in long form: one
    row per test and vmapped seed (``seed_index`` 0 .. S - 1, S the length of the row's
    reward_mean; a value logged once for all seeds repeats), columns ``EVAL_COLUMNS``, a missing
    value NaN."""
    import pandas as pd

    values = ("reward_mean", "reward_std", "success_rate")
    records = []
    for r in rows:
        if r.get("event") != "eval":
            continue
        v = {k: r.get(k) for k in values}
        rm = v["reward_mean"]
        n = len(rm) if isinstance(rm, list) else max(len(x) if isinstance(x, list) else 1 for x in v.values())
        where = (r.get("stage"), r.get("map"), r.get("task"), r.get("task_map"), r.get("env_steps"))
        for i in range(n):
            at = [(x[i] if i < len(x) else None) if isinstance(x, list) else x for x in v.values()]
            records.append((*where, i, *map(_num, at)))
    return pd.DataFrame.from_records(records, columns=list(EVAL_COLUMNS))


def _per_step_seeds(df, column: str):
    """(steps, [per-seed values of ``column`` at each step]) of one curve's rows, in step order."""
    g = df.groupby("env_steps", sort=True)[column].agg(list)
    return g.index.to_numpy(), g.tolist()


def _curves(rows: Sequence[dict], stage: int, bounds: dict | None = None) -> dict:
    """{task_map: (steps, mean, low, high)} of the eval rows of one stage, in step order: the mean
    test reward over the run's seeds and its 95% bootstrap interval over them (``seed_band``; NaN
    with one seed), clipped to ``bounds[task_map]`` (``reward_bounds_by_map``) where given."""
    df = eval_frame(rows)
    df = df[df["stage"] == stage]
    out = {}
    for m, g in df.groupby("task_map", sort=False):
        steps, per_step = _per_step_seeds(g, "reward_mean")
        out[m] = (steps, *seed_band(per_step, (bounds or {}).get(m)))
    return out


def astar_rewards(rows: Iterable[dict]) -> dict:
    return {r["test_map"]: r["reward_mean"] for r in rows if r.get("event") == "astar"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_run(run_dir: str | os.PathLike, rows: Sequence[dict], title: str = "") -> list[str]:
    """``curves_stage<k>_<map>.png`` per stage: the test reward against the stage's env steps, one
    line per task tested (the mean over the run's seeds, the band its 95% bootstrap interval over
    seeds clipped to the map's reachable reward, ``reward_bounds``, from the run's config.yaml;
    no band with one seed), the A* reward of each map dashed (the paper's Fig. 4)."""
    stages = sorted({r["stage"] for r in rows if r.get("event") == "eval"})
    if not stages:
        return []
    plt = _pyplot()
    bounds = reward_bounds_by_map([read_config(run_dir)])
    astar = astar_rewards(rows)
    maps = {r["stage"]: r["map"] for r in rows if "stage" in r and "map" in r}
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    order = []
    paths = []
    for k in stages:
        curves = _curves(rows, k, bounds)
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        for m in curves:
            if m not in order:
                order.append(m)
        for m, (x, y, lo, hi) in curves.items():
            c = colors[order.index(m) % len(colors)]
            ax.plot(x, y, color=c, label=f"test on {m}")
            ax.fill_between(x, lo, hi, color=c, alpha=0.2, linewidth=0)
            if m in astar:
                ax.axhline(astar[m], color=c, linestyle="--", linewidth=1, label=f"A* on {m}")
        ax.set_xlabel(f"env steps (stage {k}: {maps.get(k, '?')})")
        ax.set_ylabel("average test reward")
        ax.set_title(title or f"stage {k}", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = os.path.join(run_dir, f"curves_stage{k}_{maps.get(k, k)}.png")
        media.save_png(fig, path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


# ---- runs and sweeps ------------------------------------------------------------------------


def load_run(run_dir: str | os.PathLike) -> tuple[dict, list[dict]]:
    """(the run's resolved config.yaml as a dict, its metrics rows)."""
    cfg = read_config(run_dir)
    rows = runlog.read_rows(os.path.join(run_dir, runlog.METRICS))
    agent = cfg.get("agent") or {}
    if agent.get("kind") == "sf_rl" and is_sf_rl_paper(agent):  # e.g. a run from before the learning form
        cfg = {**cfg, "method": _paper_name(cfg.get("method"))}
        rows = [{**r, "method": _paper_name(r["method"])} if "method" in r else r for r in rows]
    return cfg, rows


def read_config(run_dir: str | os.PathLike) -> dict:
    """A run's resolved config.yaml as a dict ({} where it has none)."""
    import yaml

    p = os.path.join(run_dir, "config.yaml")
    if not os.path.exists(p):
        return {}
    with open(p, encoding="utf-8") as f:
        return yaml.safe_load(f) or {}


def _paper_name(method):
    """``sf_rl`` / ``sf_rl_transfer`` of an SF-RL run in the paper's form -> ``..._paper``."""
    return method + "_paper" if method in ("sf_rl", "sf_rl_transfer") else method


def find_runs(root: str | os.PathLike) -> list[str]:
    """Run directories (those holding a metrics.jsonl) under ``root``, sorted."""
    out = []
    for d, dirs, files in os.walk(root):
        dirs[:] = sorted(x for x in dirs if not x.startswith(".") and x not in ("checkpoints", "tb"))
        if runlog.METRICS in files:
            out.append(d)
    return sorted(out)


def table1_markdown(rows: Sequence[dict]) -> str:
    """Table 1 from the rows of many runs: per test map, A* then each method and pretrain / transfer
    pair; seeds pooled (success = total successes / total episodes; reward and steps mean ± std
    over all episodes), then the spread across seeds (each seed's successes; the mean ± std of
    the seeds' reward means)."""
    import pandas as pd

    keys = ["test_map", "method", "pretrain_map", "transfer_map"]
    # a sweep member's method names its point (method_of)
    df = pd.DataFrame([{**table1(r), "method": method_of(r)} for r in rows], columns=list(TABLE1_KEYS))
    astar = df["method"] == "astar"
    df = df[~astar | ~df[keys].astype(str).duplicated()]  # the same starts in every run: one A* row per map
    rank = {m: i for i, m in enumerate(METHODS)}
    groups = dict(list(df.groupby(keys, sort=False, dropna=False)))
    order = sorted(groups, key=lambda k: (k[0], rank.get(k[1], len(rank)), k[1], str(_none(k[2])), str(_none(k[3]))))
    lines = [
        "| test on | method | pre-train on / transfer to | success | per seed | reward | reward over seeds "
        "| steps | seeds |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for key in order:
        g = groups[key]
        test_map, method, pre, tr = (_none(k) for k in key)
        rm, rs = pooled(g["reward_mean"].to_numpy(float), g["reward_std"].to_numpy(float))
        sm, ss = pooled(g["steps_mean"].to_numpy(float), g["steps_std"].to_numpy(float))
        succ = f"{int(g['successes'].sum())}/{int(g['episodes'].sum())}"
        where = "" if method == "astar" else f"{pre} / {tr or '-'}"
        per_seed = ", ".join(str(int(x)) for x in g.sort_values("seed", kind="stable")["successes"])
        seed_means = g["reward_mean"].to_numpy(float)
        spread = f"{seed_means.mean():.3f} ± {seed_means.std():.3f}" if len(g) > 1 else ""
        lines.append(
            f"| {test_map} | {method} | {where} | {succ} | {per_seed} | {rm:.3f} ± {rs:.3f} | {spread} "
            f"| {sm:.2f} ± {ss:.2f} | {len(g)} |"
        )
    return "\n".join(lines) + "\n"


def _none(v):
    """None for pandas' missing values (a None key comes back from a groupby as NaN)."""
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else v


def stage_method(cfg: dict, k: int) -> str:
    """The method a run's stage k is an instance of: a transfer agent's stage 0 learns from scratch
    (DQN-Finetune's and DQN-FixFeature's stage 0 is DQN, SF-RL-Transfer's is SF-RL), so it is
    labelled with the from-scratch method; later stages keep the run's method."""
    agent = cfg.get("agent") or {}
    if k == 0 and agent.get("transfer", "none") != "none" and agent.get("kind"):
        return method_name(agent["kind"], "none", agent)
    return cfg.get("method") or "?"


def curves_by_map(runs: Sequence[tuple[dict, list[dict]]]) -> dict:
    """{(map, method): [(task, seed, {env_steps: (reward_mean, reward_std, success_rate)})]}: every stage's
    periodic test on its own map, from every run, the method as ``stage_method`` (so DQN on
    task=map2 and DQN-Finetune's stage 1 of map1_to_map2 meet on one Map2 panel, the paper's
    Fig. 4a). Env steps are the stage's own; the supervised learner's are matched updates.

    Transfer agents that differ only in their transfer (DQN-Finetune and DQN-FixFeature, say)
    run the same stage 0; of such copies of one stage-0 run (same config but for agent.transfer
    and method) only the first is kept, so a seed is not drawn twice."""
    out = defaultdict(list)
    seen_stage0 = set()
    for cfg, rows in runs:
        task = (cfg.get("task") or {}).get("name")
        seed0 = int(cfg.get("seed", 0) or 0)
        labels = member_labels(cfg)  # a sweep: each member's curve goes to its point's method
        df = eval_frame(rows)
        df = df[df["stage"].notna() & (df["stage"] == df["task"])].fillna({"reward_std": 0.0})
        for k, stage_df in df.groupby("stage", sort=True):
            k = int(k)
            if k == 0 and stage_method(cfg, 0) != cfg.get("method"):  # a relabelled stage 0
                same = {**cfg, "method": None, "agent": {**(cfg.get("agent") or {}), "transfer": None}}
                sig = json.dumps(same, sort_keys=True, default=str)
                if sig in seen_stage0:
                    continue
                seen_stage0.add(sig)
            # a test logged twice at one step (never in one run): the last one's values
            stage_df = stage_df.drop_duplicates(["env_steps", "seed_index"], keep="last").sort_values("env_steps")
            key = (stage_df["task_map"].iloc[-1], stage_method(cfg, k))
            for i, seed_df in stage_df.groupby("seed_index", sort=True):
                vals = seed_df[["reward_mean", "reward_std", "success_rate"]].itertuples(index=False, name=None)
                seed, method = (
                    (labels[int(i)][0], f"{key[1]} [{labels[int(i)][1]}]") if labels else (seed0 + int(i), key[1])
                )
                out[(key[0], method)].append((task, seed, dict(zip(seed_df["env_steps"].tolist(), vals))))
    return dict(out)


def _mean_over_seeds(seeds, steps, j: int) -> dict:
    """{step: mean over the seeds' finite values of field j} (0 reward_mean, 2 success_rate) of
    ``curves_by_map`` entries; NaN where no seed has one."""
    import pandas as pd

    table = pd.DataFrame([{st: v[j] for st, v in c.items()} for _, _, c in seeds], columns=list(steps), dtype=float)
    means = table.replace([np.inf, -np.inf], np.nan).mean(axis=0, skipna=True)
    return {st: float(means[st]) for st in steps}


def _astar_all(runs) -> dict:
    astar = {}
    for _, rows in runs:
        astar.update(astar_rewards(rows))
    return astar


def _reward_ylim(late_lows, lows, highs):
    """(bottom, top) for a reward axis whose early points (random play before learning starts,
    often 10x the later scale) would squash every curve flat, else None: the axis then starts
    below the lowest mean over the second half of any curve, the earlier points drawn off it."""
    if not late_lows:
        return None
    top, late = max(highs), min(late_lows)
    span = max(top - late, 1.0)
    bottom = late - 0.25 * span
    return (bottom, top + 0.1 * span) if min(lows) < bottom - span else None


def plot_sweep(out_dir: str | os.PathLike, runs: Sequence[tuple[dict, list[dict]]]) -> list[str]:
    """``fig4_<map>.png`` per map: the periodic test reward on that map of every method (the mean
    over seeds, the band its 95% bootstrap interval over seeds, ``seed_band``, clipped to the map's
    reachable reward, ``reward_bounds``), A* dashed -- the paper's Fig. 4, a panel per map;
    transfer stages and from-scratch runs of other tasks on the same map are drawn together
    (``curves_by_map``)."""
    groups = curves_by_map(runs)
    if not groups:
        return []
    plt = _pyplot()
    bounds = reward_bounds_by_map(cfg for cfg, _ in runs)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    rank = {m: i for i, m in enumerate(METHODS)}
    astar = _astar_all(runs)
    paths = []
    for map_k in sorted({m for m, _ in groups}):
        fig, (ax, ax_s) = plt.subplots(1, 2, figsize=(10, 3.8))
        late_lows, lows, highs = [], [], []  # for the reward axis (see _reward_ylim)
        for method in sorted((m for mk, m in groups if mk == map_k), key=lambda m: (rank.get(m, 99), m)):
            seeds = groups[(map_k, method)]
            steps = sorted(set().union(*(c.keys() for _, _, c in seeds)))
            x = np.array(steps)
            y, lo, hi = seed_band([[c[st][0] for _, _, c in seeds if st in c] for st in steps], bounds.get(map_k))
            c = colors[rank.get(method, len(rank)) % len(colors)]
            ax.plot(x, y, color=c, label=f"{method} ({len(seeds)} seeds)")
            ax.fill_between(x, lo, hi, color=c, alpha=0.15, linewidth=0)
            late_lows.append(float(np.nanmin(y[len(y) // 2 :])))
            lows.append(float(np.nanmin(y)))
            highs.append(float(np.nanmax(y)))
            ax_s.plot(x, list(_mean_over_seeds(seeds, steps, 2).values()), color=c, label=method)
        if map_k in astar:
            ax.axhline(astar[map_k], color="k", linestyle="--", linewidth=1, label="A*")
            highs.append(astar[map_k])
        ylim = _reward_ylim(late_lows, lows, highs)
        if ylim is not None:
            ax.set_ylim(*ylim)
            ax.text(
                0.01,
                0.01,
                "earlier tests (before learning starts) lie below the axis",
                transform=ax.transAxes,
                fontsize=7,
                color="0.4",
            )
        ax.set_title(f"test reward on {map_k} (mean over seeds, 95% bootstrap CI)", fontsize=9)
        ax_s.set_title(f"test success rate on {map_k} (mean over seeds)", fontsize=9)
        ax_s.set_ylim(-0.02, 1.02)
        for a in (ax, ax_s):
            a.set_xlabel("env steps of the stage (supervised: matched updates)")
            a.grid(alpha=0.3)
        ax.set_ylabel("average test reward")
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = os.path.join(out_dir, f"fig4_{map_k}.png")
        media.save_png(fig, path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _first_at_least(curve: dict, threshold: float):
    for step, value in curve.items():
        if value >= threshold:
            return step
    return None


def _per_seed_steps(seeds, threshold) -> dict:
    """{"task/seed": first step at the threshold} of ``curves_by_map`` entries. Two runs with one
    label (sweeps made before a seed's label named its keys: ``sfjax.cli.loop.Loop.key``) are both
    kept, the second as "task/seed#2"."""
    out = {}
    for t, sd, c in seeds:
        name, n = f"{t}/{sd}", 1
        while name in out:
            n += 1
            name = f"{t}/{sd}#{n}"
        out[name] = _first_at_least({st: v[0] for st, v in c.items()}, threshold)
    return out


def steps_to_astar(runs: Sequence[tuple[dict, list[dict]]], frac: float = 0.9) -> list[dict]:
    """Fig. 4's "how fast": per map and method (``curves_by_map``), the first env step of the stage
    at which the periodic test reward reaches ``frac`` of the A* return on that map (for a negative
    A* return, A* - (1 - frac) |A*|), for the mean over all seeds and for each seed (None: never
    within the stage); and the first at which the mean test success rate reaches ``frac`` (the
    "satisfactory performance" of the paper's Sec. VI-B, which it does not define)."""
    groups = curves_by_map(runs)
    astar = _astar_all(runs)
    rank = {m: i for i, m in enumerate(METHODS)}
    out = []
    for map_k, method in sorted(groups, key=lambda g: (g[0], rank.get(g[1], 99), g[1])):
        if map_k not in astar:
            continue
        a = astar[map_k]
        threshold = frac * a if a >= 0 else a - (1 - frac) * abs(a)
        seeds = groups[(map_k, method)]
        steps = sorted(set().union(*(c.keys() for _, _, c in seeds)))
        out.append(
            dict(
                map=map_k,
                method=method,
                tasks=sorted({str(t) for t, _, _ in seeds}),
                astar_reward=a,
                fraction=frac,
                threshold=threshold,
                steps_mean_curve=_first_at_least(_mean_over_seeds(seeds, steps, 0), threshold),
                per_seed=_per_seed_steps(seeds, threshold),
                success_threshold=frac,
                steps_success_mean_curve=_first_at_least(_mean_over_seeds(seeds, steps, 2), frac),
                last_test_step=steps[-1] if steps else None,
            )
        )
    return out


def steps_to_astar_markdown(rows: Sequence[dict]) -> str:
    lines = [
        "| map | method | reward threshold | mean curve reaches it at | per task/seed | mean success rate >= 0.9 at |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        never = f"not by {r['last_test_step']}"
        per = ", ".join(f"{sd}: {st if st is not None else '-'}" for sd, st in r["per_seed"].items())
        succ = r.get("steps_success_mean_curve")
        lines.append(
            f"| {r['map']} | {r['method']} | {r['threshold']:.3f} "
            f"| {r['steps_mean_curve'] if r['steps_mean_curve'] is not None else never} | {per} "
            f"| {succ if succ is not None else never} |"
        )
    return "\n".join(lines) + "\n"


def one_astar_per_map(rows: Sequence[dict]) -> list[dict]:
    """``rows`` with only the first A* row of each map: every run tests the same starts."""
    seen, out = set(), []
    for r in rows:
        if r["method"] == "astar":
            if r["test_map"] in seen:
                continue
            seen.add(r["test_map"])
        out.append(r)
    return out


def _flat(d, prefix=""):
    """A nested config as {dotted.key: value}."""
    out = {}
    for k, v in (d or {}).items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


# keys that say where and how a run logged, not what it learned
_COMPARE_IGNORE = ("hydra.", "log.", "resume", "out_dir")


@functools.lru_cache(maxsize=1)
def code_defaults() -> dict:
    """{agent.* / network.* / run.*: default} of ``sfjax.agent.config``'s dataclasses, lists for
    tuples (as a run's config.yaml writes them). Made once; read only."""
    import dataclasses

    from sfjax.agent import config as c

    out = {}
    for section, cls in (("agent", c.AgentConfig), ("network", c.NetworkConfig), ("run", c.RunConfig)):
        for f in dataclasses.fields(cls):
            if f.default is not dataclasses.MISSING:
                v = f.default
                out[f"{section}.{f.name}"] = list(v) if isinstance(v, tuple) else v
    return out


def config_diff(cfg: dict, ref: dict) -> dict:
    """{key: value} of ``cfg``'s training keys whose values differ from (or are missing in) ``ref``.
    A key that one config lacks and the code has a default for (a setting added after that run,
    e.g. agent.adam_mu_rounding) counts as that default: the run ran with what the default does;
    a removed option that holds the behaviour kept (``cli.compose.RETIRED``) counts as absent."""
    from sfjax.cli.compose import RETIRED

    kept = {f"{name}.{k}": v for name, keys in RETIRED.items() if isinstance(keys, dict) for k, v in keys.items()}
    kept.update({name: v for name, v in RETIRED.items() if not isinstance(v, dict)})  # top-level keys (shard)
    a, b = ({k: v for k, v in _flat(c).items() if k not in kept or v != kept[k]} for c in (cfg, ref))
    # a run from before sweep existed: one point on one device
    sweep = {**{f"sweep.agent.{k}": None for k in member_lib.MEMBER_KEYS}, "sweep.devices": 1}
    keys, defaults = set(a) | set(b), {**code_defaults(), **sweep}
    for d in (a, b):
        d.update({k: defaults[k] for k in keys - set(d) if k in defaults})
    return {k: a.get(k) for k in sorted(keys) if a.get(k) != b.get(k) and not k.startswith(_COMPARE_IGNORE)}


def welch(x, y) -> tuple[float, float] | None:
    """(Welch's t of mean(x) - mean(y), its two-sided p) (None with fewer than two values a side or
    no spread): p from the t distribution with the Welch-Satterthwaite degrees of freedom, as
    ``scipy.stats.ttest_ind(x, y, equal_var=False)`` gives it."""
    from scipy import stats

    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 2 or len(y) < 2:
        return None
    vx, vy = x.var(ddof=1) / len(x), y.var(ddof=1) / len(y)
    se = math.sqrt(vx + vy)
    if se == 0:
        return None
    t = float((x.mean() - y.mean()) / se)
    df = (vx + vy) ** 2 / (vx**2 / (len(x) - 1) + vy**2 / (len(y) - 1))
    return t, float(2 * stats.t.sf(abs(t), df))


def welch_t(x, y) -> float | None:
    """Welch's t of mean(x) - mean(y) (``welch``'s first value)."""
    w = welch(x, y)
    return None if w is None else w[0]


def stage_summary(rows: Sequence[dict], stage: int = 0) -> dict | None:
    """One stage of one run, on the stage's own map: the final test's successes per seed, the mean
    success rate (over seeds) of every periodic test by env step, and the run's clock at the
    stage's last training chunk. None where the run has no test of that stage."""
    ev = [r for r in rows if r.get("event") == "eval" and r.get("stage") == stage]
    if not ev:
        return None
    map_k = ev[0]["map"]
    df = eval_frame({**r, "task_map": r.get("task_map", map_k)} for r in ev)
    df = df[df["task_map"] == map_k].drop_duplicates(["env_steps", "seed_index"], keep="last")
    curve = df.groupby("env_steps", sort=False)["success_rate"].mean().astype(float).to_dict()  # over seeds
    fin = [r for r in rows if r.get("event") == "final_test" and r.get("stage") == stage and r.get("test_map") == map_k]
    train = [r for r in rows if r.get("event") == "train" and r.get("stage") == stage]
    return dict(
        map=map_k,
        successes=[r["successes"] for r in fin],
        episodes=[r["episodes"] for r in fin],
        seeds=[r.get("seed") for r in fin],
        curve=dict(sorted(curve.items())),
        wall_time=train[-1]["wall_time"] if train else None,
    )


# keys in which the runs pooled into one row of --compare may differ: which seeds each ran
_SEED_KEYS = ("seed", "run.seed", "run.num_seeds")


def pool_summaries(sums: Sequence[dict]) -> dict:
    """One stage summary of several runs of one config on other seeds (``stage_summary``'s form):
    the final tests' seeds concatenated, the curve the seed-weighted mean at the test steps every
    run has, the clock the slowest run's."""
    maps = sorted({s["map"] for s in sums})
    if len(maps) > 1:
        raise ValueError(f"pooled runs test different maps: {', '.join(maps)}")
    steps = set.intersection(*(set(s["curve"]) for s in sums))
    w = [max(len(s["successes"]), 1) for s in sums]
    walls = [s["wall_time"] for s in sums if s["wall_time"] is not None]
    return dict(
        map=maps[0],
        successes=[n for s in sums for n in s["successes"]],
        episodes=[e for s in sums for e in s["episodes"]],
        seeds=[x for s in sums for x in s["seeds"]],
        curve={a: float(np.average([s["curve"][a] for s in sums], weights=w)) for a in sorted(steps)},
        wall_time=max(walls) if walls else None,
    )


def compare_markdown(
    runs: Sequence[tuple[str, Sequence[tuple[dict, list[dict]]]]], stage: int = 0, at: Sequence[int] | None = None
) -> str:
    """A table of runs that differ in their config (e.g. a conv_impl or a dtype against the
    default), the first row the reference: each row's config keys that differ from it, the final
    test's successes (total and per seed), the mean over seeds of the final success rate with its
    95% bootstrap interval over seeds (``mean_ci``; none with one seed), Welch's t of the per-seed
    final success rates against the first row's and its two-sided p (``welch``), the mean test
    success rate at the env steps ``at`` (default: about five of
    the first row's test steps), and the run's clock at the stage's end (compile included; runs
    sharing a GPU run slower). A row is (name, [(config, metrics rows), ...]): several runs of one
    config on other seeds pool into one row (their configs may differ only in the seed keys, which
    the row's config column then leaves out; its clock is the slowest run's)."""
    sums, cfgs = [], []
    for name, members in runs:
        ss = [stage_summary(rows, stage) for _, rows in members]
        if any(s is None for s in ss):
            raise ValueError(f"no test of stage {stage} in: {name}")
        for cfg, _ in members[1:]:
            bad = [k for k in config_diff(cfg, members[0][0]) if k not in _SEED_KEYS]
            if bad:
                raise ValueError(f"pooled runs of {name} differ in {', '.join(bad)} (only {', '.join(_SEED_KEYS)} may)")
        sums.append((name, len(members) > 1, ss[0] if len(ss) == 1 else pool_summaries(ss)))
        cfgs.append(members[0][0])
    ref_name, _, ref = sums[0]
    if at is None:  # five of the reference's test steps after 0, evenly spread, its last included
        steps = [a for a in ref["curve"] if a > 0] or list(ref["curve"])
        at = [steps[i] for i in sorted(set(np.linspace(0, len(steps) - 1, min(5, len(steps))).round().astype(int)))]
    rate = lambda s: [n / e for n, e in zip(s["successes"], s["episodes"]) if e]
    head = (
        "| run | config (against the first) | final | final rate [95% CI] | t vs first | p | "
        + " | ".join(f"{a // 1000}k" if a % 1000 == 0 else str(a) for a in at)
        + " | wall at end |"
    )
    lines = [
        f"Stage {stage} ({ref['map']}): final test successes (per seed); the final success rate's mean over seeds "
        "[95% bootstrap interval over seeds]; Welch's t and its two-sided p against the first row; "
        "mean test success rate by env step.",
        "",
        head,
        "|" + "---|" * (7 + len(at)),
    ]
    for i, (name, pooled, s) in enumerate(sums):
        d = config_diff(cfgs[i], cfgs[0])
        if pooled or sums[0][1]:  # pools hold other seeds by design
            d = {k: v for k, v in d.items() if k not in _SEED_KEYS}
        diff = "(reference)" if i == 0 else ", ".join(f"{k}={v}" for k, v in d.items()) or "(same config)"
        w = None if i == 0 else welch(rate(s), rate(ref))
        tp = "- | -" if w is None else f"{w[0]:+.1f} | {w[1]:.2g}"
        mu, lo, hi = mean_ci(rate(s))
        ci = "-" if not np.isfinite(mu) else f"{mu:.3f}" + (f" [{lo:.3f}, {hi:.3f}]" if np.isfinite(lo) else "")
        fin = (
            f"{sum(s['successes'])}/{sum(s['episodes'])} ({', '.join(map(str, s['successes']))})"
            if s["successes"]
            else "-"
        )
        cells = [f"{s['curve'][a]:.2f}" if a in s["curve"] else "-" for a in at]
        wall = f"{s['wall_time']:.0f} s" if s["wall_time"] is not None else "-"
        lines.append(f"| {name} | {diff} | {fin} | {ci} | {tp} | " + " | ".join(cells) + f" | {wall} |")
    return "\n".join(lines) + "\n"


def _pools(tokens: Sequence[str]) -> list[list[str]]:
    """``A + B C`` -> [[A, B], [C]]: a standalone ``+`` joins the run dirs on its sides into one row."""
    groups, join = [], False
    for t in tokens:
        if t == "+":
            if not groups or join:
                raise ValueError("'+' must stand between two run directories")
            join = True
        elif join:
            groups[-1].append(t)
            join = False
        else:
            groups.append([t])
    if join:
        raise ValueError("'+' must stand between two run directories")
    return groups


def _compare_main(argv: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser(
        prog="python -m sfjax.report --compare",
        description="Compare runs (one table, printed; nothing written): " + compare_markdown.__doc__.split(":")[0],
    )
    p.add_argument(
        "runs",
        nargs="+",
        help="run directories (each with a metrics.jsonl); the first row is the "
        "reference; 'A + B' pools runs A and B (other seeds) into one row",
    )
    p.add_argument("--stage", type=int, default=0)
    p.add_argument("--at", default=None, help="comma list of env steps (default: about five test steps)")
    a = p.parse_args(argv)
    try:
        groups = _pools(a.runs)
    except ValueError as e:
        print(f"sfjax.report: error: --compare: {e}", file=sys.stderr)
        return 2
    loaded = []
    for group in groups:
        for d in group:
            if not os.path.exists(os.path.join(d, runlog.METRICS)):
                print(f"sfjax.report: error: --compare: no {runlog.METRICS} in {d}", file=sys.stderr)
                return 2
        loaded.append((" + ".join(group), [load_run(d) for d in group]))
    try:
        at = None if a.at is None else [int(x) for x in a.at.split(",")]
        print(compare_markdown(loaded, a.stage, at), end="")
    except ValueError as e:
        print(f"sfjax.report: error: --compare: {e}", file=sys.stderr)
        return 2
    return 0


def _write_fig4(out_dir: str, loaded: Sequence[tuple[dict, list[dict]]]) -> None:
    """``fig4_<map>.png`` and ``steps_to_astar.{json,md}`` of these runs in ``out_dir``."""
    for p in plot_sweep(out_dir, loaded):
        print(p)
    reach = steps_to_astar(loaded)
    with open(os.path.join(out_dir, "steps_to_astar.json"), "w", encoding="utf-8") as f:
        json.dump(reach, f, indent=1)
    with open(os.path.join(out_dir, "steps_to_astar.md"), "w", encoding="utf-8") as f:
        f.write(steps_to_astar_markdown(reach))
    print(os.path.join(out_dir, "steps_to_astar.md"))


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    if argv[0] == "--compare":
        return _compare_main(argv[1:])
    table1_out = fig4_out = None
    if argv[0] == "--table1":  # one Table 1 from several sweeps (e.g. runs made on different days)
        if len(argv) < 3 or not argv[1].endswith(".json"):
            print("sfjax.report: error: --table1 needs an output PATH.json and at least one ROOT", file=sys.stderr)
            return 2
        table1_out, argv = argv[1], argv[2:]
    elif argv[0] == "--fig4":  # one Fig. 4 from several sweeps: curves of one map from other sweeps
        if len(argv) < 3 or argv[1].endswith(".json"):
            print("sfjax.report: error: --fig4 needs an output directory and at least one ROOT", file=sys.stderr)
            return 2
        fig4_out, argv = argv[1], argv[2:]
    combine = table1_out is not None or fig4_out is not None  # write only the combined files
    combined_runs = []
    combined, combined_other, combined_eps = [], [], []
    for root in argv:
        runs = find_runs(root)
        if not runs:
            print(f"sfjax.report: error: no run (a directory with {runlog.METRICS}) under {root}", file=sys.stderr)
            return 2
        loaded, all_rows, other_eq, eps = [], [], [], []
        for d in runs:
            cfg, rows = load_run(d)
            if not combine:
                write_results(d, rows)
                plot_run(
                    d,
                    rows,
                    title=f"{(cfg.get('task') or {}).get('name', '')} {cfg.get('method', '')} "
                    f"seed {cfg.get('seed', '')}",
                )
            loaded.append((cfg, rows))
            other_eq += other_eq_results(rows)
            eps += eps_results(rows)
            rows_d = results(rows)
            all_rows += rows_d
            print(f"{d}: {len(rows_d)} result rows")
        all_rows = one_astar_per_map(all_rows)
        combined += all_rows
        combined_other += other_eq
        combined_eps += eps
        combined_runs += loaded
        if not combine and (len(runs) > 1 or os.path.abspath(runs[0]) != os.path.abspath(root)):
            with open(os.path.join(root, "table1.md"), "w", encoding="utf-8") as f:
                f.write(table1_markdown(all_rows) + _more_tests_markdown(other_eq, eps))
            with open(os.path.join(root, RESULTS), "w", encoding="utf-8") as f:
                json.dump(all_rows, f, indent=1)
            _write_fig4(root, loaded)
            print(os.path.join(root, "table1.md"))
    if fig4_out:
        os.makedirs(fig4_out, exist_ok=True)
        _write_fig4(fig4_out, combined_runs)
    if table1_out:
        combined = one_astar_per_map(combined)
        with open(table1_out, "w", encoding="utf-8") as f:
            json.dump(combined, f, indent=1)
        with open(table1_out[: -len(".json")] + ".md", "w", encoding="utf-8") as f:
            f.write(table1_markdown(combined) + _more_tests_markdown(combined_other, combined_eps))
        print(table1_out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
