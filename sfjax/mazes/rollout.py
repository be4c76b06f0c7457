"""Rollouts of a policy in a maze env: the Table 1 test protocol and A*-labelled samples.

A policy here is ``policy(state, rng) -> action`` on one env's State, so planners that read the
true pose (``state.info['pose']``) and networks that read ``state.obs`` plug in alike.
"""

from __future__ import annotations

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
        return dict(successes=int(np.sum(self.success)), episodes=int(r.size),
                    reward_mean=float(r.mean()), reward_std=float(r.std()),
                    steps_mean=float(s.mean()), steps_std=float(s.std()),
                    collisions_mean=float(np.mean(self.collisions)))


def evaluate(env: MazeEnv, policy: Policy, rng, num_episodes: int = 50, max_steps: int | None = None) -> EpisodeStats:
    """Run ``num_episodes`` episodes from random starts in parallel, each to the goal or the step
    limit (one lax.scan, no auto-reset). Pure: jit it with ``env``/``policy`` closed over."""
    max_steps = env.step_limit if max_steps is None else max_steps
    k_reset, k_act = jax.random.split(rng)
    states = jax.vmap(env.reset)(jax.random.split(k_reset, num_episodes))

    def body(carry, key):
        s, alive, ret, steps, coll = carry
        actions = jax.vmap(policy)(s, jax.random.split(key, num_episodes))
        s2 = jax.vmap(env.step)(s, actions)
        ret = ret + jnp.where(alive, s2.reward, 0.0)
        steps = steps + alive.astype(jnp.int32)
        coll = coll + (alive & s2.info["collided"]).astype(jnp.int32)
        success = jnp.where(alive, s2.info["success"], False)
        alive = alive & ~s2.done
        return (s2, alive, ret, steps, coll), success

    init = (states, jnp.ones(num_episodes, bool), jnp.zeros(num_episodes), jnp.zeros(num_episodes, jnp.int32),
            jnp.zeros(num_episodes, jnp.int32))
    (_, _, ret, steps, coll), succ = jax.lax.scan(body, init, jax.random.split(k_act, max_steps))
    return EpisodeStats(success=jnp.any(succ, 0), reward=ret, steps=steps, collisions=coll)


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
        return venv.step(s, a), (s.obs, a)

    _, (obs, act) = jax.lax.scan(body, states, jax.random.split(k_run, steps))
    obs = obs.reshape(-1, *obs.shape[2:])[:num_samples]
    return obs, act.reshape(-1)[:num_samples].astype(jnp.int32)
