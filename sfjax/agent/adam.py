"""The optimiser step of every learner: global-norm clipping, Adam, ``params -= lr * update``.

optax's ``chain(clip_by_global_norm(c), scale_by_adam())`` then ``apply_updates`` (Adam of Kingma
& Ba with optax's defaults; the paper only names ADAM), with Adam's first moment μ stored in
``agent.adam_mu_dtype`` and, in bf16, rounded to nearest or stochastically
(``agent.adam_mu_rounding``, below). On the GPU XLA fuses the chain into multi-output loops over
several leaves at once, near the memory bandwidth: a one-pass step gained nothing there (one
H100, 16 seeds: optax 2,006 updates/s, one fused expression per leaf 2,004, one Pallas kernel per
leaf 1,852), so the step is optax's alone.
"""

from __future__ import annotations

from typing import Any, Optional

import jax
import jax.numpy as jnp
import optax

from sfjax.agent.config import MU_DTYPES, check_mu_rounding

PyTree = Any
f32 = jnp.float32
B1, B2, EPS = 0.9, 0.999, 1e-8  # scale_by_adam's defaults


def make_adam(
    grad_clip: float, mu_dtype: str = "float32", mu_rounding: str = "nearest"
) -> optax.GradientTransformation:
    """Adam's direction (no learning rate) after global-norm clipping (none if grad_clip <= 0);
    μ stored in ``mu_dtype`` (optax's ``mu_dtype``: computed in fp32, rounded when stored), to
    nearest or (``mu_rounding='stochastic'``, bf16 only) stochastically (``scale_by_adam_sr``)."""
    parts = [optax.clip_by_global_norm(grad_clip)] if grad_clip and grad_clip > 0 else []
    if mu_rounding == "stochastic":
        return optax.chain(*parts, scale_by_adam_sr())
    return optax.chain(*parts, optax.scale_by_adam(b1=B1, b2=B2, eps=EPS, mu_dtype=jnp.dtype(mu_dtype)))


# ---- μ in bf16, rounded stochastically ------------------------------------------------------
# Why. Rounded to nearest, a bf16 μ keeps its value whenever the step (1 - β1)(g - μ) is under
# half a bf16 ulp of μ (8 bits: 0.4% of |μ|), so where the gradient's mean moves slowly μ sticks
# and the rounding errors of successive steps add up with one sign. Measured: 50 SF-RL updates
# with μ in bf16 put ω 1.1-1.65x further from float32's than μ in fp32 on five states, the gap
# growing with the updates (docs/notes/adam_mu_rounding.md).
# Stochastic rounding (round up with probability the remainder / ulp) is unbiased: E[stored] = μ,
# so the errors are zero-mean and independent between steps, and add up as a random walk. On the
# CPU it brings ω's error after 50 updates back to fp32 μ's (docs/results/update_error/cpu_mu_s*).


def _mix32(h):
    """murmur3's 32-bit finaliser: a cheap bijective hash, elementwise (XLA fuses it into the step)."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def stochastic_round_bf16(x: jax.Array, count, salt: int = 0) -> jax.Array:
    """fp32 ``x`` to bf16, rounded up or down at random with the probabilities that make it
    unbiased. The random bits are a hash of (element index, ``count``, ``salt``): no key to carry,
    the same for the same leaf and step, and a different draw at every step (``count``) and leaf
    (``salt``); seeds vmapped together share the draws, which leaves each run's rounding unbiased.
    bf16 is fp32's top 16 bits: adding 16 uniform random bits to the magnitude and dropping the
    low 16 rounds the magnitude up with probability (low bits) / 2^16."""
    x = jnp.asarray(x, f32)
    idx = jax.lax.iota(jnp.uint32, x.size).reshape(x.shape)
    step = _mix32(jnp.asarray(count).astype(jnp.uint32) * jnp.uint32(0x9E3779B1) + jnp.uint32(salt & 0xFFFFFFFF))
    r = _mix32(idx * jnp.uint32(0x27D4EB2F) ^ step) & jnp.uint32(0xFFFF)
    bits = jax.lax.bitcast_convert_type(x, jnp.uint32)
    rounded = jax.lax.bitcast_convert_type((bits + r) & jnp.uint32(0xFFFF0000), f32)
    # inf and NaN keep their bits (a NaN's payload could carry into the exponent otherwise)
    rounded = jnp.where(jnp.isfinite(x), rounded, x)
    return rounded.astype(jnp.bfloat16)  # exact: the low 16 bits are zero


def scale_by_adam_sr() -> optax.GradientTransformation:
    """``optax.scale_by_adam`` with μ stored in bf16, rounded stochastically. The same state
    (``ScaleByAdamState``, μ bf16) as ``scale_by_adam(mu_dtype=bfloat16)``, so checkpoints and
    ``init_opt`` do not depend on the rounding. The step is optax's own in fp32: μ is read into
    fp32 exactly first, where optax with a bf16 μ computes β1·μ in bf16 (one more rounding a step,
    to nearest); only the store of the new μ is stochastic."""
    inner = optax.scale_by_adam(b1=B1, b2=B2, eps=EPS)  # fp32 μ

    def init_fn(params):
        state = inner.init(params)
        return state._replace(mu=jax.tree_util.tree_map(lambda m: m.astype(jnp.bfloat16), state.mu))

    def update_fn(updates, state, params=None):
        wide = state._replace(mu=jax.tree_util.tree_map(lambda m: m.astype(f32), state.mu))
        updates, new = inner.update(updates, wide, params)
        leaves, treedef = jax.tree_util.tree_flatten(new.mu)
        mu = [stochastic_round_bf16(m, new.count, salt=i) for i, m in enumerate(leaves)]
        return updates, new._replace(mu=jax.tree_util.tree_unflatten(treedef, mu))

    return optax.GradientTransformation(init_fn, update_fn)


def apply_updates(params: PyTree, updates: PyTree, lr, mask: Optional[PyTree] = None) -> PyTree:
    """params - lr * updates (* mask), leaf dtypes kept."""
    if mask is None:
        mask = jax.tree_util.tree_map(lambda _: jnp.ones((), f32), params)
    return jax.tree_util.tree_map(lambda p, u, m: (p - lr * u.astype(f32) * m).astype(p.dtype), params, updates, mask)


class Adam:
    """``init(params)`` and ``step(grads, state, params, lr, mask, live_rows) -> (params', state')``.

    ``mask``: an optional tree of 0/1 factors on the *updates* (``tasks.slot_update_mask``: a leaf's
    mask is () or [rows, 1, ...] for stacked task slots); μ and ν move either way, as with optax.
    ``mu_dtype`` (``agent.adam_mu_dtype``): the dtype μ is stored in; ``mu_rounding``
    (``agent.adam_mu_rounding``): how a bf16 μ is rounded when stored."""

    def __init__(self, grad_clip: float, mu_dtype: str = "float32", mu_rounding: str = "nearest"):
        if mu_dtype not in MU_DTYPES:
            raise ValueError(f"agent.adam_mu_dtype={mu_dtype!r} is not one of {', '.join(MU_DTYPES)}")
        check_mu_rounding(mu_rounding, mu_dtype)
        self.grad_clip = grad_clip
        self.tx = make_adam(grad_clip, mu_dtype, mu_rounding)

    def init(self, params: PyTree):
        return self.tx.init(params)

    def step(
        self,
        grads: PyTree,
        state,
        params: PyTree,
        lr,
        mask: Optional[PyTree] = None,
        live_rows: Optional[PyTree] = None,
    ):
        """One clipped Adam step. ``live_rows`` (``tasks.live_slot_rows``, the leading rows of each
        leaf that can move) changes nothing: the rows past it are task slots whose stage has not
        begun, with zero gradients and moments and masked updates, and the step moves all rows."""
        del live_rows
        u, state = self.tx.update(grads, state, params)
        return apply_updates(params, u, lr, mask), state
