"""The optimiser step (sfjax/agent/adam.py): optax's clip + Adam, the masked update, μ in bf16."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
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
def test_step_is_optax_clip_adam_and_the_masked_update(clip):
    """Three steps are optax's clip + Adam, then params - lr * update * mask: slot 1 of psi frozen
    keeps its values while its moments move. clip=1.0 clips every step (the gradients' norm is
    ~100), 1e6 never, 0 has no clip."""
    params = _tree(jax.random.PRNGKey(0), 0.1)
    mask = {"psi": {"w": jnp.array([1.0, 0.0]).reshape(2, 1, 1)}, "fc": {"kernel": jnp.ones(()), "bias": jnp.ones(())}}
    opt = A.Adam(clip)
    tx = optax.chain(*([optax.clip_by_global_norm(clip)] if clip > 0 else []), optax.scale_by_adam())
    p, s, ref_p, ref_s = params, opt.init(params), params, tx.init(params)
    for t in range(3):
        g = _tree(jax.random.PRNGKey(10 + t), 3.0)
        p, s = jax.jit(opt.step)(g, s, p, 1e-2, mask)
        u, ref_s = tx.update(g, ref_s, ref_p)
        ref_p = jax.tree_util.tree_map(lambda x, u, m: x - 1e-2 * u * m, ref_p, u, mask)
    assert jax.tree_util.tree_structure(s) == jax.tree_util.tree_structure(ref_s)
    for a, b in zip(jax.tree_util.tree_leaves((p, s)), jax.tree_util.tree_leaves((ref_p, ref_s))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-6, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(p["psi"]["w"][1]), np.asarray(params["psi"]["w"][1]))
    assert not np.allclose(np.asarray(p["psi"]["w"][0]), np.asarray(params["psi"]["w"][0]))
    assert not np.allclose(np.asarray(s[-1].mu["psi"]["w"][1]), 0.0)


def test_live_rows_change_no_value():
    """``live_rows`` (the task slots a stage can move) is accepted and changes nothing: the step
    with it is bitwise the step without it."""
    params = _tree(jax.random.PRNGKey(0), 0.1)
    live = jax.tree_util.tree_map(lambda x: -1, params)
    live["psi"]["w"] = 1
    opt = A.Adam(1.0)
    g = _tree(jax.random.PRNGKey(1), 3.0)
    a = jax.jit(opt.step)(g, opt.init(params), params, 1e-2)
    b = jax.jit(lambda g, s, p: opt.step(g, s, p, 1e-2, None, live))(g, opt.init(params), params)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_bf16_mu_is_stored_rounded():
    """agent.adam_mu_dtype=bfloat16: μ is stored in bf16 (ν, parameters fp32), optax's ``mu_dtype``
    step (μ computed in fp32 from the stored bf16 μ, rounded when stored). Three steps stay within
    bf16's rounding of the fp32-μ run."""
    params = _tree(jax.random.PRNGKey(0), 0.1)
    opts = {"bf16": A.Adam(1.0, mu_dtype="bfloat16"), "fp32": A.Adam(1.0)}
    state = {name: (params, o.init(params)) for name, o in opts.items()}
    for t in range(3):
        g = _tree(jax.random.PRNGKey(10 + t), 3.0)
        for name, o in opts.items():
            p, s = state[name]
            state[name] = jax.jit(o.step)(g, s, p, 1e-2)
    ref_p, ref_s = state["bf16"]
    assert {x.dtype for x in jax.tree_util.tree_leaves(ref_s[-1].mu)} == {jnp.dtype(jnp.bfloat16)}
    assert {x.dtype for x in jax.tree_util.tree_leaves((ref_p, ref_s[-1].nu))} == {jnp.dtype(jnp.float32)}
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
        A.Adam(1.0, mu_dtype="float16")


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
        o = A.Adam(0.0, **kw)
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


def test_stochastic_mu_keeps_the_state():
    """The same optax state as μ in bf16 to nearest (checkpoints do not depend on the rounding);
    the step's direction is optax's (the first step's update is fp32 μ's, exactly); bad settings
    refused."""
    params = _tree(jax.random.PRNGKey(0), 0.1)
    sr = A.Adam(1.0, mu_dtype="bfloat16", mu_rounding="stochastic")
    near = A.Adam(1.0, mu_dtype="bfloat16")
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
    for bad, says in (
        (dict(mu_rounding="up"), "nearest, stochastic"),
        (dict(mu_rounding="stochastic"), "needs agent.adam_mu_dtype=bfloat16"),
    ):
        with pytest.raises(ValueError, match=says):
            A.Adam(1.0, **bad)
