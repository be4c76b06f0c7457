"""The optimiser step of every learner: global-norm clipping, Adam, ``params -= lr * update``.

Three implementations of the same step (``agent.adam_impl``), the same optax state (so
checkpoints and ``init_opt`` do not depend on the choice):

  optax   ``chain(clip_by_global_norm(c), scale_by_adam())`` then ``apply_updates``: the
          reference. On the CPU XLA runs it as several passes over every parameter (the norm,
          the clipped gradient, μ, ν and the parameter each in their own loop: about 60 bytes
          moved per fp32 parameter); on the GPU in one multi-output loop after the norm.
  fused   one elementwise expression per leaf (``_adam_math``: clip, μ, ν, bias correction and
          the parameter step together), so XLA may fuse it into fewer passes; and only over the
          rows of task slots that the stage can move (``live_rows``, ``tasks.live_slot_rows``:
          a two-task run's first stage leaves ψ^1 alone, 11% of the optimiser's parameters),
          which changes no value.
  pallas  ``_adam_math`` as one Pallas kernel per large leaf on the GPU: one read of p, g, μ, ν
          and one write of p, μ, ν (28 bytes per parameter, plus 4 for the norm), written in place
          (``input_output_aliases``). Leaves under ``PALLAS_MIN_SIZE`` elements or not divisible
          into blocks, and every leaf off the GPU, use the ``fused`` expression (the kernel is
          tested against optax in Pallas' interpret mode on the CPU, tests/test_adam.py). Live
          rows as ``fused``.

With K seeds the update is memory-bound and the parameters are a large part of what it moves
(11.8 M of them in the paper's SF network, each read and written by two Adam steps per update),
hence a one-pass step. Measured on an H100 (16 seeds, docs/RESULTS.md): on the GPU XLA already
fuses optax's chain into multi-output loops over several leaves at once, near the memory
bandwidth, so ``fused`` gains nothing and ``pallas`` is 8% slower (both timed before they
skipped the slots not yet begun); ``optax`` is the default. The maths is optax's, operation for
operation (Adam of Kingma & Ba with optax's defaults; the paper only names ADAM); the
implementations differ only by floating-point rounding order.
"""

from __future__ import annotations

from typing import Any, Optional

import jax
import jax.numpy as jnp
import optax

from sfjax.agent.config import ADAM_IMPLS, MU_DTYPES, check_mu_rounding

PyTree = Any
f32 = jnp.float32
B1, B2, EPS = 0.9, 0.999, 1e-8  # scale_by_adam's defaults
PALLAS_MIN_SIZE = 1 << 16  # smaller leaves: the fused expression (a kernel launch either way)
PALLAS_BLOCK = 4096  # elements per kernel program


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
# growing with the updates (docs/RESULTS.md, "φ's conv_2 alone, and what the chain forms share").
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
    the same in every implementation, and a different draw at every step (``count``) and leaf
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


def _adam_math(p, g, mu, nu, clip, lr_m, bc1, bc2, store_mu=None):
    """One leaf's step, optax's operations in optax's order.

    clip = (keep, g_norm, max_norm): g is kept where ``keep`` else scaled to max_norm
    (``clip_by_global_norm``); lr_m = lr x the slot mask; bc1, bc2 = 1 - b^t (bias corrections).
    Returns (p', μ', ν'); μ' in μ's dtype, rounded after the step used it in fp32 (optax's
    ``mu_dtype``), or by ``store_mu`` (fp32 μ -> stored μ) where given."""
    keep, g_norm, max_norm = clip
    g = g.astype(f32)
    g = jnp.where(keep, g, (g / g_norm) * max_norm)
    mu_dtype = mu.dtype
    if store_mu is not None:  # as scale_by_adam_sr: μ read into fp32 first (optax's bf16 μ has β1μ rounded to bf16)
        mu = mu.astype(f32)
    mu = (1 - B1) * g + B1 * mu
    nu = (1 - B2) * (g * g) + B2 * nu
    u = (mu / bc1) / (jnp.sqrt(nu / bc2) + EPS)
    return (p - lr_m * u).astype(p.dtype), (store_mu(mu) if store_mu else mu.astype(mu_dtype)), nu


def _pallas_leaf(p, g, mu, nu, scal, rows: int):
    """``_adam_math`` on one leaf as one kernel; ``scal`` [rows, 8] f32: keep, g_norm, max_norm,
    bc1, bc2, lr x mask of each row (the leaf seen as [rows, size / rows])."""
    from jax.experimental import pallas as pl

    shape, n = p.shape, p.size
    cols = n // rows
    blk = PALLAS_BLOCK
    view = lambda x: x.reshape(rows, cols)

    def kernel(s_ref, p_ref, g_ref, mu_ref, nu_ref, p_out, mu_out, nu_out):
        s = lambda j: s_ref[:, j : j + 1]  # [1, 1], broadcast over the block
        clip = (s(0) > 0, s(1), s(2))
        new_p, new_mu, new_nu = _adam_math(p_ref[...], g_ref[...], mu_ref[...], nu_ref[...], clip, s(5), s(3), s(4))
        p_out[...] = new_p
        mu_out[...] = new_mu
        nu_out[...] = new_nu

    data = pl.BlockSpec((1, blk), lambda r, j: (r, j))
    out = pl.pallas_call(
        kernel,
        out_shape=(
            jax.ShapeDtypeStruct((rows, cols), p.dtype),
            jax.ShapeDtypeStruct((rows, cols), mu.dtype),
            jax.ShapeDtypeStruct((rows, cols), f32),
        ),
        grid=(rows, cols // blk),
        in_specs=[pl.BlockSpec((1, 8), lambda r, j: (r, 0)), data, data, data, data],
        out_specs=(data, data, data),
        input_output_aliases={1: 0, 3: 1, 4: 2},
        interpret=jax.default_backend() != "gpu",
    )(scal, view(p), view(g), view(mu), view(nu))
    return tuple(x.reshape(shape) for x in out)


def _pallas_fits(x, rows: int) -> bool:
    return x.size >= PALLAS_MIN_SIZE and x.size % rows == 0 and (x.size // rows) % PALLAS_BLOCK == 0


class Adam:
    """``init(params)`` and ``step(grads, state, params, lr, mask) -> (params', state')``.

    ``mask``: an optional tree of 0/1 factors on the *updates* (``tasks.slot_update_mask``: a leaf's
    mask is () or [rows, 1, ...] for stacked task slots); μ and ν move either way, as with optax.
    ``use_pallas_off_gpu``: run the Pallas kernel (interpreted) off the GPU too, for tests.
    ``mu_dtype`` (``agent.adam_mu_dtype``): the dtype μ is stored in, under every impl."""

    def __init__(
        self,
        grad_clip: float,
        impl: str = "optax",
        use_pallas_off_gpu: bool = False,
        mu_dtype: str = "float32",
        mu_rounding: str = "nearest",
    ):
        if impl not in ADAM_IMPLS:
            raise ValueError(f"agent.adam_impl={impl!r} is not one of {', '.join(ADAM_IMPLS)}")
        if mu_dtype not in MU_DTYPES:
            raise ValueError(f"agent.adam_mu_dtype={mu_dtype!r} is not one of {', '.join(MU_DTYPES)}")
        check_mu_rounding(mu_rounding, mu_dtype, impl)
        self.grad_clip, self.impl, self.pallas_off_gpu = grad_clip, impl, use_pallas_off_gpu
        self.stochastic = mu_rounding == "stochastic"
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
        """``live_rows`` (fused / pallas only): a tree like ``params`` of ints, the leading rows of
        each leaf that can move (-1: all). Rows past it are task slots whose stage has not begun
        (``tasks.live_slot_rows``): their gradients and moments are exactly zero and their updates
        masked, so skipping them changes no value, it only saves their reads and writes."""
        if self.impl == "optax":
            u, state = self.tx.update(grads, state, params)
            return apply_updates(params, u, lr, mask), state
        if live_rows is not None:
            return self._step_live(grads, state, params, lr, mask, live_rows)
        adam = state[-1]  # ScaleByAdamState after the clip's EmptyState (optax.chain's tuple)
        if self.grad_clip and self.grad_clip > 0:  # clip_by_global_norm's operations
            sq = optax.tree.norm(grads, squared=True)
            keep = jnp.squeeze(jnp.sqrt(sq) < self.grad_clip)
            g_norm = jnp.sqrt(jnp.where(keep, 1.0, sq))
            max_norm = jnp.asarray(self.grad_clip, f32)
        else:
            keep, g_norm, max_norm = jnp.asarray(True), jnp.ones((), f32), jnp.ones((), f32)
        count = optax.safe_increment(adam.count)
        bc1 = (1 - B1**count).astype(f32)
        bc2 = (1 - B2**count).astype(f32)
        if mask is None:
            mask = jax.tree_util.tree_map(lambda _: jnp.ones((), f32), params)
        pallas = self.impl == "pallas" and (jax.default_backend() == "gpu" or self.pallas_off_gpu)
        treedef = jax.tree_util.tree_structure(params)
        leaves = zip(
            treedef.flatten_up_to(params),
            treedef.flatten_up_to(grads),
            treedef.flatten_up_to(adam.mu),
            treedef.flatten_up_to(adam.nu),
            treedef.flatten_up_to(mask),
        )
        new_p, new_mu, new_nu = [], [], []
        for i, (p, g, mu, nu, m) in enumerate(leaves):
            lr_m = (lr * jnp.asarray(m, f32)).astype(f32)
            rows = int(lr_m.size)
            if self.stochastic:  # as scale_by_adam_sr: the same draw for the same (leaf, step)
                out = _adam_math(
                    p,
                    g,
                    mu,
                    nu,
                    (keep, g_norm, max_norm),
                    lr_m,
                    bc1,
                    bc2,
                    store_mu=lambda x, i=i: stochastic_round_bf16(x, count, salt=i),
                )
            elif pallas and _pallas_fits(p, rows):
                shared = jnp.stack([keep.astype(f32), g_norm, max_norm, bc1, bc2])
                scal = jnp.concatenate(
                    [jnp.broadcast_to(shared, (rows, 5)), lr_m.reshape(rows, 1), jnp.zeros((rows, 2), f32)], axis=1
                )
                out = _pallas_leaf(p, g, mu, nu, scal, rows)
            else:
                out = _adam_math(p, g, mu, nu, (keep, g_norm, max_norm), lr_m, bc1, bc2)
            for acc, x in zip((new_p, new_mu, new_nu), out):
                acc.append(x)
        unflat = lambda xs: jax.tree_util.tree_unflatten(treedef, xs)
        new_adam = adam._replace(count=count, mu=unflat(new_mu), nu=unflat(new_nu))
        return unflat(new_p), tuple(state[:-1]) + (new_adam,)

    def _step_live(self, grads, state, params, lr, mask, live_rows):
        """``step`` on each leaf's first ``live_rows`` rows, the rest left as they are."""
        treedef = jax.tree_util.tree_structure(params)
        n = treedef.flatten_up_to(live_rows)
        cut = lambda tree: jax.tree_util.tree_unflatten(
            treedef, [x if r < 0 else x[:r] for x, r in zip(treedef.flatten_up_to(tree), n)]
        )
        cut_mask = (
            None
            if mask is None
            else jax.tree_util.tree_unflatten(
                treedef, [m if r < 0 or jnp.ndim(m) == 0 else m[:r] for m, r in zip(treedef.flatten_up_to(mask), n)]
            )
        )
        adam = state[-1]
        live_state = tuple(state[:-1]) + (adam._replace(mu=cut(adam.mu), nu=cut(adam.nu)),)
        new_p, new_state = self.step(cut(grads), live_state, cut(params), lr, cut_mask)
        new_adam = new_state[-1]

        def paste(full, part):
            return jax.tree_util.tree_unflatten(
                treedef,
                [
                    y if r < 0 else jax.lax.dynamic_update_slice_in_dim(x, y, 0, 0)
                    for x, y, r in zip(treedef.flatten_up_to(full), treedef.flatten_up_to(part), n)
                ],
            )

        out_adam = new_adam._replace(mu=paste(adam.mu, new_adam.mu), nu=paste(adam.nu, new_adam.nu))
        return paste(params, new_p), tuple(new_state[:-1]) + (out_adam,)
