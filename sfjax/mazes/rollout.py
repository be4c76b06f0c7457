"""Rollouts of a policy in a maze env: the Table 1 test protocol and A*-labelled samples.

A policy here is ``policy(state, rng) -> action`` on one env's State, so planners that read the
true pose (``state.info['pose']``) and networks that read ``state.obs`` plug in alike.
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sfjax.mazes import astar
from sfjax.mazes.env import MazeEnv, State
from sfjax.mazes.wrappers import batched

Policy = Callable[[State, jax.Array], jax.Array]


class EpisodeStats(NamedTuple):
    """Per-episode results: arrays [num_episodes]."""

    success: jax.Array
    reward: jax.Array  # undiscounted return
    steps: jax.Array
    collisions: jax.Array

    def summary(self) -> dict:
        """The paper's Table 1 columns (population std over episodes)."""
        r, s = np.asarray(self.reward), np.asarray(self.steps)
        return dict(
            successes=int(np.sum(self.success)),
            episodes=int(r.size),
            reward_mean=float(r.mean()),
            reward_std=float(r.std()),
            steps_mean=float(s.mean()),
            steps_std=float(s.std()),
            collisions_mean=float(np.mean(self.collisions)),
        )


class Trace(NamedTuple):
    """What ``evaluate(..., trace=True)`` records besides the stats. ``pose`` [T + 1, N, 3]: every
    episode's (x, y, yaw) at its start and after each of the T = max_steps steps (episode n's own
    are the first ``steps[n] + 1``; later ones are the env stepped on past its end and mean
    nothing); ``frames`` [T + 1, *obs_shape] the observations of episode ``frames_of`` at the same
    times (None without)."""

    pose: jax.Array
    frames: jax.Array | None


def evaluate(
    env: MazeEnv,
    policy: Policy,
    rng,
    num_episodes: int = 50,
    max_steps: int | None = None,
    trace: bool = False,
    frames_of: int | None = None,
):
    """Run ``num_episodes`` episodes from random starts in parallel, each to the goal or the step
    limit (one lax.scan, no auto-reset). Pure: jit it with ``env``/``policy`` closed over.

    Returns EpisodeStats; with ``trace``, (EpisodeStats, Trace): the poses of every episode and,
    where ``frames_of`` names an episode, its observations (the same starts, actions and numbers
    as without)."""
    max_steps = env.step_limit if max_steps is None else max_steps
    k_reset, k_act = jax.random.split(rng)
    states = jax.vmap(env.reset)(jax.random.split(k_reset, num_episodes))
    record = lambda s: (s.info["pose"], None if frames_of is None else s.obs[frames_of])

    def body(carry, key):
        s, alive, ret, steps, coll = carry
        actions = jax.vmap(policy)(s, jax.random.split(key, num_episodes))
        s2 = jax.vmap(env.step)(s, actions)
        ret = ret + jnp.where(alive, s2.reward, 0.0)
        steps = steps + alive.astype(jnp.int32)
        coll = coll + (alive & s2.info["collided"]).astype(jnp.int32)
        success = jnp.where(alive, s2.info["success"], False)
        alive = alive & ~s2.done
        return (s2, alive, ret, steps, coll), ((success, record(s2)) if trace else success)

    init = (
        states,
        jnp.ones(num_episodes, bool),
        jnp.zeros(num_episodes),
        jnp.zeros(num_episodes, jnp.int32),
        jnp.zeros(num_episodes, jnp.int32),
    )
    (_, _, ret, steps, coll), out = jax.lax.scan(body, init, jax.random.split(k_act, max_steps))
    succ = out[0] if trace else out
    stats = EpisodeStats(success=jnp.any(succ, 0), reward=ret, steps=steps, collisions=coll)
    if not trace:
        return stats
    (pose0, frame0), (poses, frames) = record(states), out[1]
    pose = jnp.concatenate([pose0[None], poses])
    frames = None if frames_of is None else jnp.concatenate([frame0[None], frames])
    return stats, Trace(pose=pose, frames=frames)


def astar_policy(env: MazeEnv) -> Policy:
    """The A* planner with the true model: replans from the true pose every step."""
    plan = astar.make_policy(env.layout)
    return lambda state, rng: plan(state.info["pose"])


def labelled_samples(env: MazeEnv, rng, num_samples: int, num_envs: int = 256):
    """A*-labelled observations for the supervised baseline (the paper used 1.6e5).

    Runs ``num_envs`` auto-resetting envs under the A* policy with full localisation and records
    (obs, A* action) at every step, so stacks, poses and noise are those the learner will meet.
    Returns (obs [num_samples, *obs_shape], actions [num_samples] int32).
    """
    steps = -(-num_samples // num_envs)
    venv = batched(env)
    policy = astar_policy(env)
    k_reset, k_run = jax.random.split(rng)
    states = venv.reset(jax.random.split(k_reset, num_envs))

    def body(s, key):
        a = jax.vmap(policy)(s, jax.random.split(key, num_envs))
        return venv.step(s, a), (s.obs, a, s.done)

    # One extra round per 16 covers the terminal states (no decision to imitate there) we drop.
    rounds = steps + steps // 16 + 1
    _, (obs, act, done) = jax.lax.scan(body, states, jax.random.split(k_run, rounds))
    obs, act, keep = obs.reshape(-1, *obs.shape[2:]), act.reshape(-1), ~done.reshape(-1)
    idx = jnp.nonzero(keep, size=num_samples, fill_value=0)[0]  # first num_samples decisions
    return obs[idx], act[idx].astype(jnp.int32)


def astar_rows(maps, test_seed: int = 12345, episodes: int = 50, **env_overrides) -> list[dict]:
    """Table 1 rows of the A* planner on each map (the paper's protocol: 50 random starts)."""
    from sfjax.mazes.make import make_env

    rows = []
    for name in maps:
        env = make_env(name, **env_overrides)
        t = time.perf_counter()
        stats = jax.jit(lambda k: evaluate(env, astar_policy(env), k, episodes))(jax.random.PRNGKey(test_seed))
        row = dict(test_map=env.layout.name, pretrain_map=None, transfer_map=None, method="astar", seed=test_seed)
        row.update(stats.summary())
        row["wall_s"] = round(time.perf_counter() - t, 2)
        rows.append(row)
    return rows


def main(argv=None):
    import argparse
    import json
    import os

    from sfjax.mazes.layout import registered

    p = argparse.ArgumentParser(
        prog="python -m sfjax.mazes.rollout", description="A* with the true model on every map, Table 1 protocol."
    )
    p.add_argument("--maps", nargs="*", default=None, help="default: every registered map")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--test-seed", type=int, default=12345)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    rows = astar_rows(args.maps or registered(), args.test_seed, args.episodes)
    print(f"{'map':6s} {'success':>8s} {'reward':>16s} {'steps':>16s}")
    for r in rows:
        print(
            f"{r['test_map']:6s} {r['successes']:>3d}/{r['episodes']:<4d} {r['reward_mean']:7.3f} +- {r['reward_std']:5.3f}"
            f" {r['steps_mean']:7.3f} +- {r['steps_std']:5.3f}"
        )
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out + ".tmp", "w") as f:
            json.dump(
                dict(
                    command="python -m sfjax.mazes.rollout " + " ".join(argv or __import__("sys").argv[1:]),
                    device=str(jax.devices()[0]),
                    jax=jax.__version__,
                    rows=rows,
                ),
                f,
                indent=2,
            )
        os.replace(args.out + ".tmp", args.out)


if __name__ == "__main__":
    main()
