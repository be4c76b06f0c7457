"""The paper's 50-start test of a trained policy on any map, with its rollout video and trajectory plot.

    python -m sfjax.eval RUN_DIR                         # the last stage's policy on its own map
    python -m sfjax.eval RUN_DIR --stage 1 --task map1 --map map2 --seed all --video gif
    python -m sfjax.eval RUN_DIR --layout my_maze.txt --epsilon 0.05 --out /tmp/ev
    python -m sfjax.eval astar --map map3                # the A* planner with the true model

    res = sfjax.evaluate(run_dir, map="map2", seed="all")    # or a sfjax.load_policy(...) Policy
    res.summary(0)  # {successes, episodes, reward_mean, reward_std, steps_mean, steps_std, ...}

The test is ``rollout.evaluate``, the one the trainer's final test (Table 1) and A* rows run:
``episodes`` (default the run's run.final_test_episodes, 50) starts drawn from
``PRNGKey(test_seed)`` (default the run's run.test_seed), every episode to the goal or the map's
step limit, ε-greedy with ε = ``epsilon`` (default the export's agent.eps_eval, what the final test
used). So on the stage's own map, with the defaults, the numbers are the run's final_test row.
The map (default: the tested task's) takes the run's env overrides of that task (image size,
observation kind, frame stack: the network's input; a step limit set by the task).

Written into ``out_dir`` (default ``RUN_DIR/eval/stage<k>_<task map>_on_<map>[_eps<ε>][_eq<n>]``):
``eval.json`` (below), ``trajectories_seed<label>.png`` per seed (``media.plot_trajectories``) and
``rollout_seed<label>_ep<i>.mp4`` (or ``.gif``) of episode ``video_episode`` of the first seed.
eval.json::

    {"format": 1, "date", "device", "run", "policy": {path, stage, task, task_map, eq, epsilon},
     "test_map", "test_source", "env_overrides", "test_seed", "episodes", "step_limit",
     "rewards": {step, goal, collision},
     "seeds": [{"seed": label, "summary": {...Table 1 columns...},
                "episodes": [{"start": [x, y, yaw], "success", "return", "steps", "collisions"}]}],
     "media": {"video": path | null, "plots": [path, ...]}}

Stages are numbered from 0, as everywhere in sfjax (``task.stages[k]``, metrics.jsonl,
``RUN_DIR/policy/stage<k>``).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import sys
from typing import Any, Optional, Sequence, Union

import numpy as np

FORMAT = 1
EVAL_DIR = "eval"
RESULT_FILE = "eval.json"
ASTAR = "astar"


class EvalError(ValueError):
    """A test that cannot run as asked (the message names what is wrong); raised before any compile."""


@dataclasses.dataclass
class EvalResult:
    """The test of one policy (each of its seeds) on one map. ``data`` is eval.json's dict;
    ``traces`` the rollouts per seed (``rollout.EpisodeStats``, ``rollout.Trace``)."""

    data: dict
    traces: list = dataclasses.field(default_factory=list, repr=False)
    layout: Any = dataclasses.field(default=None, repr=False)
    out_dir: Optional[str] = None
    frames: Any = dataclasses.field(default=None, repr=False)  # the video's frames, uint8 [N, h, w, 3]

    def write(self) -> str:
        """eval.json into ``out_dir``; returns its path."""
        os.makedirs(self.out_dir, exist_ok=True)
        path = os.path.join(self.out_dir, RESULT_FILE)
        _write_json(path, self.data)
        return path

    def summary(self, i: int = 0) -> dict:
        """The Table 1 columns of the i-th tested seed."""
        return dict(self.data["seeds"][i]["summary"])

    @property
    def seeds(self) -> list:
        return [s["seed"] for s in self.data["seeds"]]

    def table(self) -> str:
        """The results as a text table, a line per seed (and their pooled total with several)."""
        d = self.data
        pol = d["policy"]
        head = f"{d['test_map']}: {d['episodes']} starts from test seed {d['test_seed']}; " + (
            f"stage {pol['stage']} policy of task {pol['task']} ({pol['task_map']})"
            + (f", Eq. {pol['eq']}" if pol.get("eq") else "")
            + f", epsilon {pol['epsilon']:g}"
            if pol.get("stage") is not None
            else "A* with the true model"
        )
        lines = [head, f"{'seed':>6} {'success':>9} {'return':>17} {'steps':>17} {'collisions':>10}"]
        for s in d["seeds"]:
            m = s["summary"]
            lines.append(
                f"{str(s['seed']):>6} {m['successes']:>4d}/{m['episodes']:<4d} {m['reward_mean']:8.3f} ± {m['reward_std']:<6.3f}"
                f" {m['steps_mean']:8.2f} ± {m['steps_std']:<6.2f} {m['collisions_mean']:10.2f}"
            )
        if len(d["seeds"]) > 1:
            eps = [e for s in d["seeds"] for e in s["episodes"]]
            r, n = np.array([e["return"] for e in eps]), np.array([e["steps"] for e in eps])
            succ, coll = sum(e["success"] for e in eps), np.mean([e["collisions"] for e in eps])
            lines.append(
                f"{'all':>6} {succ:>4d}/{len(eps):<4d} {r.mean():8.3f} ± {r.std():<6.3f} {n.mean():8.2f} ± {n.std():<6.2f}"
                f" {coll:10.2f}"
            )
        return "\n".join(lines)


# ---- what to test: checked before any compile --------------------------------------------------


def _run_dir_of(path: str) -> Optional[str]:
    """The run directory of a run or of one of its exports (RUN_DIR/policy/stage<k>), else None."""
    from sfjax import policy as policy_lib

    path = os.path.abspath(path)
    if os.path.isdir(os.path.join(path, policy_lib.EXPORT_DIR)):
        return path
    parent = os.path.dirname(path)
    if os.path.basename(parent) == policy_lib.EXPORT_DIR:
        return os.path.dirname(parent)
    return None


def _seed_indices(seed, num_seeds: int, where: str) -> list[int]:
    if seed is None or seed == "all":
        return list(range(num_seeds))
    if isinstance(seed, str):
        try:
            seed = [int(x) for x in seed.split(",")]
        except ValueError:
            raise EvalError(f"{where}: seed must be 'all' or seed indices like 0 or 0,2; got {seed!r}") from None
    out = [int(s) for s in (seed if isinstance(seed, (list, tuple)) else [seed])]
    bad = [s for s in out if not 0 <= s < num_seeds]
    if bad:
        raise EvalError(f"{where}: seed index {bad[0]} out of range (the run has seeds 0..{num_seeds - 1})")
    return out


def load_policies(run_or_policy, task=None, stage=None, seed=None, epsilon=None, eq=None) -> list:
    """The Policy of each seed asked for (``seed``: an index, a list of them, 'all' or None = all)."""
    from sfjax import policy as policy_lib

    if isinstance(run_or_policy, policy_lib.Policy):
        return [run_or_policy]
    path = os.fspath(run_or_policy)
    if not os.path.exists(path):
        raise EvalError(f"{path}: no such run directory or policy export")
    try:
        first = policy_lib.load_policy(path, task=task, stage=stage, seed=0, eq=eq)
        with open(os.path.join(first.path, policy_lib.CONFIG_FILE), encoding="utf-8") as f:
            meta = json.load(f)
        idx = _seed_indices(seed, meta["num_seeds"], path)
        pols = []
        for i in idx:
            eps = epsilon
            if eps is None:  # the final test's: agent.eps_eval (per seed where vmapped)
                e = meta.get("eps_eval", 0.0)
                eps = float((e[i] if isinstance(e, list) else e) or 0.0)
            pols.append(policy_lib.load_policy(first.path, task=first.task, seed=i, epsilon=eps, eq=eq))
    except policy_lib.PolicyExportError as e:
        raise EvalError(str(e)) from None
    except ValueError as e:
        if isinstance(e, EvalError):
            raise
        raise EvalError(str(e)) from None
    return pols


def test_env_spec(pol, map=None, layout=None) -> tuple[str, dict]:
    """(make_env source, overrides) of the map to test ``pol`` on: ``map`` (a registered name) or
    ``layout`` (a file), else the policy's own task; the overrides are the task's (the network's
    input and the task's settings). Checked here: the layout parses, the config is valid."""
    from sfjax.mazes import env as env_lib, layout as layout_lib

    if map is not None and layout is not None:
        raise EvalError("give --map or --layout, not both")
    overrides = dict(pol.env_overrides) if pol is not None else {}
    if map is None and layout is None:
        if pol is None:
            raise EvalError("the A* test needs a map: --map NAME or --layout FILE")
        source = pol.env_source
    elif map is not None:
        if map.lower() not in layout_lib.registered():
            raise EvalError(f"unknown map {map!r} (maps: {', '.join(layout_lib.registered())}; a file: --layout)")
        source = map.lower()
    else:
        if not os.path.isfile(layout):
            raise EvalError(f"{layout}: no such layout file")
        source = os.path.abspath(layout)
    try:
        lay = layout_lib.load(source)
        env_lib.make_config(lay, **overrides).validate()
    except (layout_lib.LayoutError, ValueError) as e:
        raise EvalError(str(e)) from None
    return source, overrides


# ---- the test -----------------------------------------------------------------------------------

_FNS: dict = {}


def _test_fn(env, pol, episodes: int):
    """``fn(rng, frames_of)``: the jitted test of ``pol``'s network (its parameters, memory and ε
    arguments, not constants: one compile serves every seed, ε and video episode of one shape),
    or of A* where ``pol`` is None; ``frames_of`` the episode whose observations are recorded."""
    import jax

    from sfjax.agent import acting
    from sfjax.mazes import rollout

    if pol is None:
        key = (id(env), ASTAR, episodes)
        if key not in _FNS:
            plan = rollout.astar_policy(env)
            run = lambda rng, e: rollout.evaluate(env, plan, rng, episodes, trace=True, frames_of=e)
            _FNS[key] = (env, jax.jit(run))  # (the env kept alive: its id is in the key)
        return _FNS[key][1]
    key = (id(env), pol.agent, pol.network, pol.task, pol.stage, pol.eq, pol.observation_shape, episodes)
    if key not in _FNS:
        apply = pol.apply

        def run(params, memory, eps, rng, e):
            def act(state, r):
                return acting.eps_greedy(r, apply(params, memory, state.obs[None]), eps)[0]

            return rollout.evaluate(env, act, rng, episodes, trace=True, frames_of=e)

        _FNS[key] = (env, jax.jit(run))
    fn = _FNS[key][1]
    return lambda rng, e: fn(pol.params, pol.memory, np.float32(pol.epsilon), rng, e)


def _default_out(root: Optional[str], pol, test_map: str) -> Optional[str]:
    """``root/eval/stage<k>_<task map>_on_<map>[_eps<ε>][_eq<n>]`` (A*: ``root/eval/astar_on_<map>``)."""
    if root is None:
        return None
    if pol is None:
        return os.path.join(root, EVAL_DIR, f"astar_on_{test_map}")
    name = f"stage{pol.stage}_{pol.task_map}_on_{test_map}"
    if pol.epsilon:
        name += f"_eps{pol.epsilon:g}"
    if pol.eq is not None:
        name += f"_eq{pol.eq}"
    return os.path.join(root, EVAL_DIR, name)


def _device() -> str:
    import jax

    d = jax.devices()[0]
    return f"{d.platform}: {getattr(d, 'device_kind', str(d))}"


def evaluate(
    run_or_policy: Union[str, os.PathLike, Any],
    *,
    map: Optional[str] = None,
    layout: Optional[str] = None,
    task: Union[int, str, None] = None,
    stage: Optional[int] = None,
    seed: Union[int, str, Sequence[int], None] = None,
    epsilon: Optional[float] = None,
    eq: Optional[int] = None,
    episodes: Optional[int] = None,
    test_seed: Optional[int] = None,
    video: str = "mp4",
    video_episode: int = 0,
    plot: bool = True,
    out_dir: Union[str, os.PathLike, None] = None,
    out_root: Optional[str] = None,
    write: bool = True,
    env=None,
    command: Optional[str] = None,
) -> EvalResult:
    """The 50-start test of a run's policy (a run directory, an export, a ``load_policy`` Policy,
    or ``"astar"``: the A* planner with the true model) on ``map`` / ``layout`` (default: the
    task's); see the module's docstring. ``seed``: seed indices ('all' / None: every seed of the
    run). ``video``: mp4, gif or none (of episode ``video_episode`` of the first seed); ``plot``:
    the trajectory PNGs; ``write``: eval.json and the media into ``out_dir`` (default
    ``RUN_DIR/eval/<stage, task, map>``; without a run directory, an export alone or A*, under
    ``out_root`` where given, else nothing is written). ``env``: an env already made for this
    test (the training loop's)."""
    import jax

    from sfjax import media
    from sfjax.agent import config as C
    from sfjax.mazes import layout as layout_lib

    if video not in media.VIDEO_FORMATS:
        raise EvalError(f"video must be one of {', '.join(media.VIDEO_FORMATS)}, got {video!r}")
    astar = isinstance(run_or_policy, str) and run_or_policy == ASTAR and not os.path.exists(run_or_policy)
    pols = [None] if astar else load_policies(run_or_policy, task, stage, seed, epsilon, eq)
    run_dir = None
    if not astar:
        run_dir = _run_dir_of(pols[0].path)
    source, overrides = test_env_spec(pols[0], map, layout)
    run_cfg = {}
    if pols[0] is not None:  # the export's run config: the final test's episodes and seed
        from sfjax import policy as policy_lib

        with open(os.path.join(pols[0].path, policy_lib.CONFIG_FILE), encoding="utf-8") as f:
            run_cfg = json.load(f).get("run", {})
    if episodes is None:
        episodes = run_cfg.get("final_test_episodes") or C.RunConfig.final_test_episodes
    episodes = int(episodes)
    test_seed = int(run_cfg.get("test_seed", C.RunConfig.test_seed) if test_seed is None else test_seed)
    if episodes < 1:
        raise EvalError(f"episodes must be >= 1, got {episodes}")
    if not 0 <= video_episode < episodes:
        raise EvalError(f"video episode {video_episode} out of range (episodes 0..{episodes - 1})")
    lay = layout_lib.load(source)
    if out_dir is None:
        out_dir = _default_out(run_dir or out_root, pols[0], lay.name)
    if env is None:
        from sfjax.cli.loop import make_env

        env = make_env(source, overrides)
    if pols[0] is not None and tuple(env.observation_shape) != tuple(pols[0].observation_shape):
        raise EvalError(
            f"{lay.name}: observations {tuple(env.observation_shape)}, the network takes {pols[0].observation_shape}"
        )
    cfg = env.config
    data = dict(
        format=FORMAT,
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        device=_device(),
        command=command,
        run=run_dir,
        policy=dict(method=ASTAR)
        if astar
        else dict(
            path=pols[0].path,
            stage=pols[0].stage,
            task=pols[0].task,
            task_map=pols[0].task_map,
            eq=pols[0].eq,
            epsilon=pols[0].epsilon,
        ),
        test_map=lay.name,
        test_source=source,
        env_overrides=overrides,
        test_seed=test_seed,
        episodes=episodes,
        step_limit=int(cfg.step_limit),
        rewards=dict(step=cfg.step_reward, goal=cfg.goal_reward, collision=cfg.collision_reward),
        seeds=[],
        media=dict(video=None, plots=[]),
    )
    traces = []
    for i, pol in enumerate(pols):
        fn = _test_fn(env, pol, episodes)
        stats, trace = jax.device_get(fn(jax.random.PRNGKey(test_seed), np.int32(video_episode)))
        traces.append((stats, trace))
        start = np.asarray(trace.pose[0])
        eps = [
            dict(
                start=[float(v) for v in start[n]],
                success=bool(stats.success[n]),
                **{"return": float(stats.reward[n])},
                steps=int(stats.steps[n]),
                collisions=int(stats.collisions[n]),
            )
            for n in range(episodes)
        ]
        label = ASTAR if pol is None else pol.seed
        data["seeds"].append(dict(seed=label, summary=stats.summary(), episodes=eps))
    res = EvalResult(data=data, traces=traces, layout=lay, out_dir=None if out_dir is None else os.fspath(out_dir))
    if write and out_dir is not None:
        write_media(res, video=video, plot=plot, video_episode=video_episode, channels=env.channels)
        res.write()
    return res


def _write_json(path: str, data: dict) -> None:
    from sfjax import runlog

    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(runlog.to_jsonable(data), f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


def write_media(res: EvalResult, video: str = "mp4", plot: bool = True, video_episode: int = 0, channels: int = 1):
    """The trajectory plots (one per seed) and the video of ``res`` into ``res.out_dir``; their
    paths go to ``res.data['media']``."""
    from sfjax import media

    os.makedirs(res.out_dir, exist_ok=True)
    for s, (stats, trace) in zip(res.data["seeds"], res.traces):
        if plot:
            path = os.path.join(res.out_dir, f"trajectories_seed{s['seed']}.png")
            title = f"{res.data['test_map']}: {int(np.sum(stats.success))}/{len(stats.success)} reached the goal"
            if s["seed"] != ASTAR:
                title += f" (seed {s['seed']})"
            res.data["media"]["plots"].append(
                media.plot_trajectories(path, res.layout, trace.pose, stats.steps, stats.success, title)
            )
    if video != "none" and res.traces:
        stats, trace = res.traces[0]
        if trace.frames is not None:
            n = int(stats.steps[video_episode])
            frames = media.video_frames(res.layout, trace.pose[:, video_episode], trace.frames, n, channels)
            seed = res.data["seeds"][0]["seed"]
            path = os.path.join(res.out_dir, f"rollout_seed{seed}_ep{video_episode}.{video}")
            res.data["media"]["video"] = media.write_video(path, frames)
            res.frames = frames
    return res


# ---- the command line ---------------------------------------------------------------------------


def _parser():
    import argparse

    p = argparse.ArgumentParser(
        prog="python -m sfjax.eval",
        description="The paper's 50-start test of a run's policy on any map, with a rollout video and a "
        "trajectory plot (eval.json, trajectories_seed*.png, rollout_*.mp4).",
    )
    p.add_argument("run", help="a run directory, a policy export (RUN_DIR/policy/stage<k>), or 'astar'")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--map", default=None, help="a registered map to test on (default: the task's)")
    g.add_argument("--layout", default=None, help="a layout file to test on")
    p.add_argument("--task", default=None, help="the task (index or map name) whose head acts (default: the stage's)")
    p.add_argument("--stage", type=int, default=None, help="the stage's export, from 0 (default: the last)")
    p.add_argument("--seed", default="all", help="seed indices: 'all' (default), 0, or 0,2")
    p.add_argument("--epsilon", type=float, default=None, help="epsilon-greedy's epsilon (default: agent.eps_eval)")
    p.add_argument("--eq", type=int, default=None, choices=(8, 9), help="an SF-RL old task's test-time equation")
    p.add_argument("--episodes", type=int, default=None, help="default: the run's run.final_test_episodes (50)")
    p.add_argument("--test-seed", type=int, default=None, help="the starts' key (default: the run's run.test_seed)")
    p.add_argument("--video", default="mp4", choices=("mp4", "gif", "none"))
    p.add_argument("--video-episode", type=int, default=0, help="the episode the video shows")
    p.add_argument("--no-plot", action="store_true", help="no trajectory plot")
    p.add_argument(
        "--out",
        default=None,
        help="output directory (default: RUN_DIR/eval/<stage, task, map>; A*: ./eval/astar_on_<map>)",
    )
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    a = _parser().parse_args(argv)
    task = a.task
    if task is not None and task.lstrip("-").isdigit():
        task = int(task)
    try:
        res = evaluate(
            a.run,
            map=a.map,
            layout=a.layout,
            task=task,
            stage=a.stage,
            seed=a.seed,
            epsilon=a.epsilon,
            eq=a.eq,
            episodes=a.episodes,
            test_seed=a.test_seed,
            video=a.video,
            video_episode=a.video_episode,
            plot=not a.no_plot,
            out_dir=a.out,
            out_root=os.curdir,  # an export outside a run, or A*: ./eval/...
            command="python -m sfjax.eval " + " ".join(argv),
        )
    except EvalError as e:
        print(f"sfjax.eval: error: {e}", file=sys.stderr)
        return 2
    print(res.table())
    for p in [os.path.join(res.out_dir, RESULT_FILE)] + res.data["media"]["plots"] + [res.data["media"]["video"]]:
        if p:
            print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
