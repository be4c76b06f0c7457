"""ε-greedy acting: the linear exploration schedule and action selection (pure, jit/vmap-able).

The schedule runs on the stage's env-step counter (``TrainState.env_steps``): ε = eps_start until
``learning_starts`` env steps have been taken (the replay is being filled by a uniformly random
policy when eps_start = 1), then linearly to eps_end over ``eps_decay_steps`` env steps, then
constant. The numbers come from ``TrainState.hp`` (traced float32 scalars, so seeds vmapped into
one program may use different schedules); only ``learning_starts`` is static.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def epsilon(env_steps, hp: dict, learning_starts: int) -> jax.Array:
    """ε after ``env_steps`` env steps of this stage (float32 scalar)."""
    t = jnp.asarray(env_steps, jnp.float32) - jnp.float32(learning_starts)
    frac = jnp.clip(t / jnp.maximum(hp["eps_decay_steps"], 1.0), 0.0, 1.0)
    return hp["eps_start"] + (hp["eps_end"] - hp["eps_start"]) * frac


def eps_greedy(rng: jax.Array, q: jax.Array, eps) -> jax.Array:
    """q [N, A] -> int32 actions [N]: uniform random with probability ε, else argmax_a q.

    Ties in argmax go to the lowest action index (jnp.argmax); with continuous network outputs
    exact ties do not occur in practice.
    """
    n, a = q.shape
    k_explore, k_action = jax.random.split(rng)
    explore = jax.random.uniform(k_explore, (n,)) < eps
    random_a = jax.random.randint(k_action, (n,), 0, a, dtype=jnp.int32)
    return jnp.where(explore, random_a, jnp.argmax(q, axis=-1).astype(jnp.int32))
