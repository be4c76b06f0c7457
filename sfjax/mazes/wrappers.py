"""Wrappers for training: a batch of environments with auto-reset (Brax style).

``AutoReset`` resets on the *next* step (Gymnasium's "next-step" autoreset): the step that ends an
episode returns its terminal observation with ``done`` (so a replay can store the terminal frame
and learn the goal's reward on arriving there); the following step ignores its action, starts a
new episode at a random start, and returns its first observation with ``info['reset'] = True``,
reward 0 and ``done`` False. That transition (terminal frame -> first frame) is not experience:
learners must drop it. Each step renders exactly one frame either way.
``VmapEnv`` maps ``reset``/``step`` over a leading batch axis of envs.
"""

from __future__ import annotations

import jax

from sfjax.mazes.env import MazeEnv, State


class Wrapper:
    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)


class AutoReset(Wrapper):
    def step(self, state: State, action) -> State:
        inner = self.env
        while isinstance(inner, Wrapper):
            inner = inner.env
        return inner._step(state, action, auto_reset=True)


class VmapEnv(Wrapper):
    """reset(rngs [N, 2]) and step(states, actions [N]) over N environments."""

    def reset(self, rng, pose=None) -> State:
        if pose is None:
            return jax.vmap(self.env.reset)(rng)
        return jax.vmap(self.env.reset)(rng, pose)

    def step(self, state: State, action) -> State:
        return jax.vmap(self.env.step)(state, action)

    def render(self, state: State):
        return jax.vmap(self.env.render)(state)


def batched(env: MazeEnv, auto_reset: bool = True) -> VmapEnv:
    """The training env: ``VmapEnv(AutoReset(env))``."""
    return VmapEnv(AutoReset(env) if auto_reset else env)
