"""The optimiser step's three implementations (agent.adam_impl) against optax's chain."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfjax.agent import adam as A

pytestmark = pytest.mark.kernels


def _tree(key, scale):
    k = jax.random.split(key, 3)
    return {
        "psi": {"w": scale * jax.random.normal(k[0], (2, 64, 64))},
        "fc": {"kernel": scale * jax.random.normal(k[1], (128, 64)), "bias": scale * jax.random.normal(k[2], (7,))},
    }


@pytest.mark.parametrize("clip", [0.0, 1.0, 1e6])
def test_fused_and_pallas_steps_equal_optax(monkeypatch, clip):
    """Three steps of every implementation agree with optax's clip + Adam + apply_updates, slot
    mask included (slot 1 of psi frozen: its parameters keep their values, its moments move);
    the optax state structure is the same, so checkpoints do not depend on agent.adam_impl.
    clip=1.0 clips every step (the gradients' norm is ~100), 1e6 never, 0 has no clip."""
    monkeypatch.setattr(A, "PALLAS_MIN_SIZE", 1024)  # the test-sized leaves take the kernel path
    monkeypatch.setattr(A, "PALLAS_BLOCK", 512)
    params = _tree(jax.random.PRNGKey(0), 0.1)
    mask = {"psi": {"w": jnp.array([1.0, 0.0]).reshape(2, 1, 1)}, "fc": {"kernel": jnp.ones(()), "bias": jnp.ones(())}}
    opts = {impl: A.Adam(clip, impl, use_pallas_off_gpu=True) for impl in A.ADAM_IMPLS}
    state = {impl: (params, o.init(params)) for impl, o in opts.items()}
    for t in range(3):
        g = _tree(jax.random.PRNGKey(10 + t), 3.0)
        for impl, o in opts.items():
            p, s = state[impl]
            state[impl] = jax.jit(o.step)(g, s, p, 1e-2, mask)
    ref_p, ref_s = state["optax"]
    for impl in ("fused", "pallas"):
        p, s = state[impl]
        assert jax.tree_util.tree_structure(s) == jax.tree_util.tree_structure(ref_s)
        for a, b in zip(jax.tree_util.tree_leaves((p, s)), jax.tree_util.tree_leaves((ref_p, ref_s))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-6, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(ref_p["psi"]["w"][1]), np.asarray(params["psi"]["w"][1]))
    assert not np.allclose(np.asarray(ref_p["psi"]["w"][0]), np.asarray(params["psi"]["w"][0]))
    assert not np.allclose(np.asarray(ref_s[-1].mu["psi"]["w"][1]), 0.0)


def test_pallas_step_vmaps_over_seeds(monkeypatch):
    """The trainer vmaps the update over seeds: the kernel's batching gives each seed its own
    step (equal to optax seed by seed), with per-seed learning rates."""
    monkeypatch.setattr(A, "PALLAS_MIN_SIZE", 1024)
    monkeypatch.setattr(A, "PALLAS_BLOCK", 512)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    params = jax.vmap(lambda k: _tree(k, 0.1))(keys)
    grads = jax.vmap(lambda k: _tree(k, 3.0))(jax.random.split(jax.random.PRNGKey(2), 2))
    lr = jnp.array([1e-2, 1e-3])
    opt, ref = A.Adam(1.0, "pallas", use_pallas_off_gpu=True), A.Adam(1.0, "optax")
    out = jax.jit(jax.vmap(lambda g, p, r: opt.step(g, opt.init(p), p, r)))(grads, params, lr)
    want = jax.jit(jax.vmap(lambda g, p, r: ref.step(g, ref.init(p), p, r)))(grads, params, lr)
    for a, b in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-6, atol=1e-7)


def test_unknown_adam_impl_is_refused():
    with pytest.raises(ValueError, match="optax, fused, pallas"):
        A.Adam(1.0, "sgd")


@pytest.mark.parametrize("impl", ["fused", "pallas"])
def test_live_rows_skip_changes_no_value(monkeypatch, impl):
    """Skipping the rows of task slots not yet begun (zero gradients, zero moments, masked
    updates) gives bitwise the step over whole leaves; a leaf with no live row is left as it is."""
    monkeypatch.setattr(A, "PALLAS_MIN_SIZE", 1024)
    monkeypatch.setattr(A, "PALLAS_BLOCK", 512)
    params = {
        "psi": {"w": jax.random.normal(jax.random.PRNGKey(0), (3, 64, 64))},
        "B": {"w": jax.random.normal(jax.random.PRNGKey(1), (3, 8, 8))},
        "fc": {"kernel": jax.random.normal(jax.random.PRNGKey(2), (128, 64))},
    }
    live = {"psi": {"w": 2}, "B": {"w": 0}, "fc": {"kernel": -1}}
    mask = {
        "psi": {"w": jnp.array([1.0, 1.0, 0.0]).reshape(3, 1, 1)},
        "B": {"w": jnp.zeros((3, 1, 1))},
        "fc": {"kernel": jnp.ones(())},
    }
    rows = jnp.arange(3).reshape(3, 1, 1)
    opt = A.Adam(1.0, impl, use_pallas_off_gpu=True)
    p, s, p2, s2 = params, opt.init(params), params, opt.init(params)
    for t in range(3):
        g = jax.tree_util.tree_map(lambda x: 3.0 * jax.random.normal(jax.random.PRNGKey(10 + t), x.shape), params)
        g = {
            "psi": {"w": jnp.where(rows < 2, g["psi"]["w"], 0.0)},
            "B": {"w": jnp.zeros_like(g["B"]["w"])},
            "fc": g["fc"],
        }
        p, s = jax.jit(opt.step)(g, s, p, 1e-2, mask)
        p2, s2 = jax.jit(lambda g, s, p: opt.step(g, s, p, 1e-2, mask, live))(g, s2, p2)  # rows static
    for a, b in zip(jax.tree_util.tree_leaves((p, s)), jax.tree_util.tree_leaves((p2, s2))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(p2["psi"]["w"][2]), np.asarray(params["psi"]["w"][2]))
    assert not np.array_equal(np.asarray(p2["psi"]["w"][1]), np.asarray(params["psi"]["w"][1]))


def test_bf16_mu_is_stored_rounded_and_every_impl_agrees(monkeypatch):
    """agent.adam_mu_dtype=bfloat16: μ is stored in bf16 (ν, parameters fp32) under every impl,
    and fused / pallas give optax's ``mu_dtype`` step (μ computed in fp32 from the stored bf16 μ,
    rounded when stored). Three steps stay within bf16's rounding of the fp32-μ run."""
    monkeypatch.setattr(A, "PALLAS_MIN_SIZE", 1024)
    monkeypatch.setattr(A, "PALLAS_BLOCK", 512)
    params = _tree(jax.random.PRNGKey(0), 0.1)
    opts = {impl: A.Adam(1.0, impl, use_pallas_off_gpu=True, mu_dtype="bfloat16") for impl in A.ADAM_IMPLS}
    opts["fp32"] = A.Adam(1.0, "optax")
    state = {impl: (params, o.init(params)) for impl, o in opts.items()}
    for t in range(3):
        g = _tree(jax.random.PRNGKey(10 + t), 3.0)
        for impl, o in opts.items():
            p, s = state[impl]
            state[impl] = jax.jit(o.step)(g, s, p, 1e-2)
    ref_p, ref_s = state["optax"]
    assert {x.dtype for x in jax.tree_util.tree_leaves(ref_s[-1].mu)} == {jnp.dtype(jnp.bfloat16)}
    assert {x.dtype for x in jax.tree_util.tree_leaves((ref_p, ref_s[-1].nu))} == {jnp.dtype(jnp.float32)}
    for impl in ("fused", "pallas"):
        p, s = state[impl]
        assert jax.tree_util.tree_structure(s) == jax.tree_util.tree_structure(ref_s)
        for a, b in zip(jax.tree_util.tree_leaves((p, s)), jax.tree_util.tree_leaves((ref_p, ref_s))):
            assert a.dtype == b.dtype
            np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b, np.float32), rtol=1e-2, atol=1e-6)
    fp_p, fp_s = state["fp32"]
    for a, b in zip(jax.tree_util.tree_leaves(ref_s[-1].mu), jax.tree_util.tree_leaves(fp_s[-1].mu)):
        # each stored μ is off by half a bf16 ulp of its size; later steps carry that error on
        np.testing.assert_allclose(
            np.asarray(a, np.float32), np.asarray(b), rtol=0, atol=2**-7 * float(np.abs(np.asarray(b)).max())
        )
        assert not np.array_equal(np.asarray(a, np.float32), np.asarray(b))  # rounded: not fp32's μ
    step = lambda p: jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x, y: x - y, p, params))
    for a, b in zip(step(ref_p), step(fp_p)):  # three steps of 1e-2: the same within rounding
        np.testing.assert_allclose(
            np.asarray(a), np.asarray(b), rtol=0, atol=2**-7 * float(np.abs(np.asarray(b)).max())
        )


def test_unknown_mu_dtype_is_refused():
    with pytest.raises(ValueError, match="float32, bfloat16"):
        A.Adam(1.0, "optax", mu_dtype="float16")


def test_stochastic_rounding_is_unbiased_and_picks_a_neighbour():
    """stochastic_round_bf16: each value goes to one of its two bf16 neighbours, up with probability
    (remainder / ulp), so the mean of many draws is the value; round-to-nearest is off by the
    remainder every time. A new draw at every count and salt; inf and NaN pass through."""
    x = jnp.full((100_000,), 1.0 + 3 * 2**-10, jnp.float32)  # 3/8 of an ulp (2^-7) above 1
    y = np.asarray(A.stochastic_round_bf16(x, 5, 0), np.float32)
    assert set(np.unique(y)) == {1.0, 1.0 + 2**-7}
    assert abs(y.mean() - float(x[0])) < 2e-5 and abs((y > 1).mean() - 3 / 8) < 0.01
    assert float(x.astype(jnp.bfloat16)[0]) == 1.0  # to nearest: 3/8 ulp lost, always
    neg = np.asarray(A.stochastic_round_bf16(-x, 5, 0), np.float32)  # the magnitude, sign kept
    np.testing.assert_array_equal(neg, -y)
    draws = [np.asarray(A.stochastic_round_bf16(x[:64], c, s), np.float32) for c, s in ((5, 0), (6, 0), (5, 1))]
    assert not np.array_equal(draws[0], draws[1]) and not np.array_equal(draws[0], draws[2])
    exact = jnp.asarray([0.0, -2.0, 1.5, jnp.inf, -jnp.inf], jnp.float32)
    np.testing.assert_array_equal(np.asarray(A.stochastic_round_bf16(exact, 1), np.float32), np.asarray(exact))
    assert np.isnan(np.asarray(A.stochastic_round_bf16(jnp.asarray([jnp.nan]), 1), np.float32)).all()


def test_stochastic_mu_follows_a_slow_mean_that_nearest_loses():
    """Why agent.adam_mu_rounding=stochastic: a gradient whose mean sits just off μ. Rounded to
    nearest, a bf16 μ never moves from its start (each step is under half an ulp); rounded
    stochastically it reaches the mean, as the fp32 μ does."""
    params = {"w": jnp.zeros((4096,), jnp.float32)}
    g = {"w": jnp.full((4096,), 1.0 + 2**-9, jnp.float32)}  # a quarter ulp above 1.0 in bf16
    runs = {}
    for name, kw in (
        ("fp32", {}),
        ("nearest", dict(mu_dtype="bfloat16")),
        ("stochastic", dict(mu_dtype="bfloat16", mu_rounding="stochastic")),
    ):
        o = A.Adam(0.0, "optax", **kw)
        s = o.init(params)
        s = s[:-1] + (s[-1]._replace(mu={"w": jnp.ones((4096,), s[-1].mu["w"].dtype)}),)  # μ starts at 1
        step = jax.jit(o.step)
        p = params
        for _ in range(60):
            p, s = step(g, s, p, 1e-3)
        runs[name] = np.asarray(s[-1].mu["w"], np.float32)
    want = 1.0 + 2**-9 * (1 - 0.9**60)  # fp32: geometric approach to the mean
    np.testing.assert_allclose(runs["fp32"], want, rtol=1e-6)
    assert (runs["nearest"] == 1.0).all()  # stuck
    assert abs(runs["stochastic"].mean() - want) < 2e-4 < abs(1.0 - want)


def test_stochastic_mu_keeps_the_state_and_every_impl_agrees(monkeypatch):
    """The same optax state as μ in bf16 to nearest (checkpoints do not depend on the rounding);
    the step's direction is optax's (the first step's update is fp32 μ's, exactly); fused draws
    the same bits as optax for the same leaf and step, live rows or not; bad settings refused."""
    params = _tree(jax.random.PRNGKey(0), 0.1)
    sr = A.Adam(1.0, "optax", mu_dtype="bfloat16", mu_rounding="stochastic")
    near = A.Adam(1.0, "optax", mu_dtype="bfloat16")
    fused = A.Adam(1.0, "fused", mu_dtype="bfloat16", mu_rounding="stochastic")
    s0 = sr.init(params)
    assert jax.tree_util.tree_structure(s0) == jax.tree_util.tree_structure(near.init(params))
    assert [x.dtype for x in jax.tree_util.tree_leaves(s0)] == [
        x.dtype for x in jax.tree_util.tree_leaves(near.init(params))
    ]
    g = _tree(jax.random.PRNGKey(1), 3.0)
    p_sr, s_sr = jax.jit(sr.step)(g, s0, params, 1e-2)
    p_near, s_near = jax.jit(near.step)(g, near.init(params), params, 1e-2)
    for a, b in zip(jax.tree_util.tree_leaves(p_sr), jax.tree_util.tree_leaves(p_near)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # μ's store comes after the step
    assert any(
        not np.array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32))
        for a, b in zip(jax.tree_util.tree_leaves(s_sr[-1].mu), jax.tree_util.tree_leaves(s_near[-1].mu))
    )
    # three steps: fused as optax; and with live rows (slot 1 of ψ never moves: zero gradient,
    # zero moments) the same again, its first rows drawing the same bits as the whole leaf's
    state = {"optax": (params, s0), "fused": (params, fused.init(params)), "live": (params, fused.init(params))}
    rows = jax.tree_util.tree_map(lambda x: -1, params)
    rows["psi"]["w"] = 1
    for t in range(3):
        g = _tree(jax.random.PRNGKey(10 + t), 3.0)
        g["psi"]["w"] = g["psi"]["w"].at[1].set(0.0)
        for name, (o, live) in (("optax", (sr, None)), ("fused", (fused, None)), ("live", (fused, rows))):
            p, s = state[name]
            state[name] = jax.jit(lambda g, s, p, o=o, live=live: o.step(g, s, p, 1e-2, live_rows=live))(g, s, p)
    for a, b in zip(jax.tree_util.tree_leaves(state["fused"]), jax.tree_util.tree_leaves(state["optax"])):
        assert a.dtype == b.dtype
        np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b, np.float32), rtol=1e-2, atol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(state["live"]), jax.tree_util.tree_leaves(state["fused"])):
        np.testing.assert_array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32))
    for bad, says in (
        (dict(mu_rounding="up"), "nearest, stochastic"),
        (dict(mu_rounding="stochastic"), "needs agent.adam_mu_dtype=bfloat16"),
        (dict(mu_rounding="stochastic", mu_dtype="bfloat16", impl="pallas"), "optax or fused"),
    ):
        with pytest.raises(ValueError, match=says):
            A.Adam(1.0, bad.pop("impl", "optax"), **bad)
