"""The state every maze env steps and the step's rules, shared by ``MazeEnv`` and ``ImageBankEnv``.

An env's ``step`` is its own ``move`` (the action's dynamics: live MJX physics, or the lattice of
an image bank) followed by ``finish_step`` (reward, termination, counters, the frame stack); an
episode starts with ``first_state``. The next-step auto-reset is ``wrappers.AutoReset``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class State:
    """One environment's state. ``info``: pose, collided, success, truncated, steps, reset, rng.
    ``metrics``: episode_return, episode_steps (of the episode that a done step ended)."""

    data: Any  # mjx.Data (MazeEnv) or image_bank.BankPose
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    info: dict
    metrics: dict


class Moved(NamedTuple):
    """An action's outcome before the step's rules: the env's new ``data`` and ``pose``, whether it
    collided, and the keys the rest of the step draws from (``rng`` the state's next key, ``k_frame``
    the frame's, ``k_reset`` a new episode's start where an auto-reset takes one)."""

    data: Any
    pose: jax.Array
    collided: jax.Array
    rng: jax.Array
    k_frame: jax.Array
    k_reset: jax.Array


class ObservationSpec:
    """Shapes and dtypes every env derives from ``self.config`` and ``self.channels``."""

    @property
    def frame_shape(self):
        return (self.config.image_size, self.config.image_size, self.channels)

    @property
    def observation_shape(self):
        return (self.config.image_size, self.config.image_size, self.channels * self.config.frame_stack)

    @property
    def obs_dtype(self):
        return jnp.float32 if self.config.obs == "depth" else jnp.uint8

    @property
    def step_limit(self) -> int:
        return self.config.step_limit


def first_state(env, data, pose, rng, k_frame) -> State:
    """The State of an episode's start at ``data`` / ``pose``: the first frame stacked
    ``frame_stack`` times, counters and flags zero; shared by every env (see finish_step)."""
    frame = env.frame(data, k_frame)
    obs = jnp.concatenate([frame] * env.config.frame_stack, axis=-1)
    zero_i, false = jnp.zeros((), jnp.int32), jnp.zeros((), bool)
    info = dict(pose=pose, collided=false, success=false, truncated=false, steps=zero_i, reset=false, rng=rng)
    metrics = dict(episode_return=jnp.zeros(()), episode_steps=zero_i)
    return State(data=data, obs=obs, reward=jnp.zeros(()), done=false, info=info, metrics=metrics)


def finish_step(env, state: State, moved: Moved) -> State:
    """Reward, termination, counters and the frame stack of a step that ``moved`` the env to
    ``moved.data`` / ``moved.pose``; shared by every env with MazeEnv's rules (``env.config``,
    ``env.frame``, ``env.channels``, ``env._goal_xy``). No reset: a done state keeps stepping."""
    cfg = env.config
    success = jnp.linalg.norm(moved.pose[:2] - env._goal_xy) < cfg.goal_radius
    reward = jnp.where(success, cfg.goal_reward, cfg.step_reward) + jnp.where(moved.collided, cfg.collision_reward, 0.0)
    reward = reward.astype(jnp.float32)
    steps = state.info["steps"] + 1
    truncated = (steps >= cfg.step_limit) & ~success
    ep_return = jnp.where(state.done, 0.0, state.metrics["episode_return"]) + reward
    ep_steps = jnp.where(state.done, 0, state.metrics["episode_steps"]) + 1
    frame = env.frame(moved.data, moved.k_frame)
    stacked = jnp.concatenate([state.obs[..., env.channels :], frame], axis=-1)
    info = dict(
        pose=moved.pose,
        collided=moved.collided,
        success=success,
        truncated=truncated,
        steps=steps,
        reset=jnp.zeros((), bool),
        rng=moved.rng,
    )
    metrics = dict(episode_return=ep_return, episode_steps=ep_steps.astype(jnp.int32))
    return State(data=moved.data, obs=stacked, reward=reward, done=success | truncated, info=info, metrics=metrics)
