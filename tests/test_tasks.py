"""Sequential transfer as data: memory snapshots, stage init, old-task Q-values, masks."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sfjax.agent import losses as L
from sfjax.agent import networks as nets
from sfjax.agent import tasks as T

K, D, A = 3, 6, 4
MODEL = nets.SFNetwork(
    obs_shape=(16, 16, 4),
    conv_features=(4, 8, 8),
    conv_padding="SAME",
    feature_dim=D,
    decoder_widths=(4, 4, 4),
    sf_hidden=8,
    num_tasks=K,
    upsample="resize_conv",
)


def _obs(n=5, seed=0, lead=()):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.integers(0, 256, lead + (n, 16, 16, 4)), jnp.uint8)


@functools.lru_cache(maxsize=None)
def _stage0():
    params = jax.jit(MODEL.init)(jax.random.key(0, impl="rbg"), _obs())["params"]
    # Make the heads / ω distinguishable so that copies and slots are really tested.
    # (B stays the identity of a fresh network.)
    leaves, tdef = jax.tree_util.tree_flatten(params["psi"])
    noise = np.random.default_rng(1)
    leaves = [x + 0.05 * noise.standard_normal(x.shape).astype(np.float32) for x in leaves]
    return dict(params, psi=jax.tree_util.tree_unflatten(tdef, leaves))


def _tree_equal(a, b):
    return all(bool(jnp.array_equal(x, y)) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


_q = jax.jit(lambda p, obs, h: MODEL.apply({"params": p}, obs, h, method=MODEL.q))
_push = jax.jit(T.push_task)
_init_stage = jax.jit(T.init_stage_from, static_argnames=("omega", "copy_psi"))


# Jitted once per form; chex fails a test if a later stage (new k, same shapes) retraces.
@jax.jit
@chex.assert_max_traces(n=1)
def _q_all_eq8(params, memory, obs):
    return T.q_values_all_tasks(MODEL, params, memory, obs, eq=8)


@jax.jit
@chex.assert_max_traces(n=1)
def _q_all_eq9(params, memory, obs):
    return T.q_values_all_tasks(MODEL, params, memory, obs, eq=9)


_q_all = {8: _q_all_eq8, 9: _q_all_eq9}


def test_memory_push_and_stage_init():
    p0 = _stage0()
    mem = T.new_memory(p0)
    assert mem.max_tasks == K and int(mem.k) == 0 and not bool(mem.mask.any())
    assert mem.omega.shape == (K, D)
    assert jax.tree_util.tree_structure(mem.phi) == jax.tree_util.tree_structure(p0["phi"])
    assert mem.phi["fc"]["kernel"].shape == (K,) + p0["phi"]["fc"]["kernel"].shape
    mem = _push(mem, p0, jnp.int32(0))
    assert int(mem.k) == 1 and mem.mask.tolist() == [True, False, False]
    np.testing.assert_array_equal(mem.omega[0], p0["omega"]["w"])
    assert _tree_equal(jax.tree_util.tree_map(lambda x: x[0], mem.phi), p0["phi"])
    assert _tree_equal(
        jax.tree_util.tree_map(lambda x: x[0], mem.psi), jax.tree_util.tree_map(lambda x: x[0], p0["psi"])
    )
    np.testing.assert_array_equal(mem.omega[1:], 0.0)

    p0b = dict(p0, B={"w": p0["B"]["w"] + 1.0})  # pretend B^i had been trained
    p1 = _init_stage(p0b, 1)
    assert _tree_equal(p1["phi"], p0["phi"]) and _tree_equal(p1["decoder"], p0["decoder"])
    for name, x in p1["psi"].items():
        np.testing.assert_array_equal(x[1], p0["psi"][name][0])  # ψ^1 <- ψ^0
        np.testing.assert_array_equal(x[0], p0["psi"][name][0])
    np.testing.assert_array_equal(p1["B"]["w"][0], p0b["B"]["w"][0])  # old map kept
    np.testing.assert_array_equal(p1["B"]["w"][1:], np.broadcast_to(np.eye(D), (K - 1, D, D)))
    np.testing.assert_array_equal(p1["omega"]["w"], p0["omega"]["w"])
    np.testing.assert_array_equal(_init_stage(p0, 1, omega="zeros")["omega"]["w"], 0.0)
    fresh = _init_stage(p0, 1, omega="init", rng=jax.random.PRNGKey(3))["omega"]["w"]
    assert fresh.shape == (D,) and not np.allclose(fresh, p0["omega"]["w"])
    with pytest.raises(ValueError):
        T.init_stage_from(p0, 1, omega="init")

    omegas = T.all_omegas(p1, mem)
    np.testing.assert_array_equal(omegas[0], p0["omega"]["w"])
    np.testing.assert_array_equal(omegas[1], p1["omega"]["w"])
    np.testing.assert_array_equal(omegas[2], 0.0)
    assert T.active_tasks(mem).tolist() == [True, True, False]
    assert T.sf_head_mask(mem).tolist() == [1.0, 1.0, 0.0]
    assert T.sf_head_mask(mem, only_current=True).tolist() == [0.0, 1.0, 0.0]


@pytest.mark.parametrize("eq", [8, 9])
def test_old_task_q_equals_old_network(eq):
    """With B = I and φ unchanged, Q^0 from the stage-1 network is the stage-0 network's Q."""
    p0 = _stage0()
    obs = _obs(seed=2)
    mem = _push(T.new_memory(p0), p0, 0)
    p1 = _init_stage(p0, 1, omega="init", rng=jax.random.PRNGKey(5))
    q_all = _q_all[eq](p1, mem, obs)
    assert q_all.shape == (K, 5, A) and q_all.dtype == jnp.float32
    np.testing.assert_allclose(q_all[0], _q(p0, obs, 0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(q_all[1], _q(p1, obs, 1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(q_all[1], T.q_current_task(MODEL, p1, mem, obs), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(q_all[2], 0.0)
    # A later stage (different k, same shapes): no retrace (assert_max_traces above).
    mem2 = _push(mem, p1, 1)
    p2 = _init_stage(p1, 2)
    q_all2 = _q_all[eq](p2, mem2, obs)
    np.testing.assert_allclose(q_all2[0], _q(p0, obs, 0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(q_all2[1], _q(p1, obs, 1), rtol=1e-5, atol=1e-6)


def test_eq9_uses_B_on_features():
    """Eq. 9 with a non-identity B^0 equals the old head applied to B^0 φ^k by hand."""
    p0 = _stage0()
    obs = _obs(seed=4)
    mem = _push(T.new_memory(p0), p0, 0)
    p1 = _init_stage(p0, 1)
    Bm = jnp.eye(D) + 0.3 * jax.random.normal(jax.random.PRNGKey(7), (D, D))
    p1 = dict(p1, B={"w": p1["B"]["w"].at[0].set(Bm)})
    q_all = _q_all[9](p1, mem, obs)
    phi = MODEL.apply({"params": p1}, obs, method=MODEL.phi)
    psi = MODEL.apply({"params": p0}, phi @ Bm.T, 0, method=MODEL.psi)
    expect = jax.vmap(L.q_old_task, (0, None, None))(psi, None, mem.omega[0])
    np.testing.assert_allclose(q_all[0], expect, rtol=1e-5, atol=1e-6)
    # Eq. 8 form of the same B: (B ψ^0(φ))ᵀ ω^0.
    psi8 = MODEL.apply({"params": p1}, phi, 0, method=MODEL.psi)
    expect8 = jax.vmap(L.q_old_task, (0, None, None))(psi8, Bm, mem.omega[0])
    np.testing.assert_allclose(_q_all[8](p1, mem, obs)[0], expect8, rtol=1e-5, atol=1e-6)


def _stage_loss(params, target_params, memory, obs_tm1, obs_t, obs_old, a, r):
    """Eq. 10 + Eq. 11 of stage k on one batch (touches every parameter group)."""
    v = {"params": params}
    phi_tm1 = MODEL.apply(v, obs_tm1, method=MODEL.phi)
    phi_t = MODEL.apply(v, obs_t, method=MODEL.phi)
    psi_tm1 = MODEL.apply(v, phi_tm1, method=MODEL.psi_all)
    psi_t = MODEL.apply({"params": target_params}, phi_t, method=MODEL.psi_all)
    omegas = T.all_omegas(params, memory)
    l10 = jax.vmap(L.sf_transfer_td_loss, (0, 0, None, 0, 0, 0, None, None))(
        phi_tm1, a, jnp.float32(0.9), phi_t, psi_tm1, psi_t, omegas, T.sf_head_mask(memory)
    )
    s = MODEL.apply({}, obs_t, method=MODEL.recon_target)
    s_hat = MODEL.apply(v, phi_t, method=MODEL.decode)
    phi_old, phi_k_old = T.feature_regression_inputs(MODEL, params, memory, obs_old)
    l11 = jax.vmap(L.feature_transfer_loss, (0, 0, None, 0, 0, 0, 0, None, None))(
        r, phi_t, params["omega"]["w"], s, s_hat, phi_old, phi_k_old, params["B"]["w"], memory.mask.astype(jnp.float32)
    )
    return l10.mean() + l11.mean()


@functools.partial(jax.jit, static_argnums=(0,))
def _step(opt, params, state, target, memory, slot_mask):
    obs = _obs(n=4, seed=9, lead=(2,))
    obs_old = _obs(n=4, seed=10, lead=(K,))
    a = jnp.array([0, 1, 2, 3])
    r = jnp.array([-0.04, 1.0, -1.0, -0.04])
    g = jax.grad(_stage_loss)(params, target, memory, obs[0], obs[1], obs_old, a, r)
    u, state = opt.update(g, state, params)
    u = jax.tree_util.tree_map(jnp.multiply, u, slot_mask)
    return optax.apply_updates(params, u), state


ADAM = optax.adam(1e-2)


def _train(params, memory, opt=ADAM, slot_mask=None, steps=3):
    target = jax.tree_util.tree_map(lambda x: x * 1.01, params)
    if slot_mask is None:
        slot_mask = jax.tree_util.tree_map(lambda x: jnp.ones((), x.dtype), params)
    state = opt.init(params)
    for _ in range(steps):
        params, state = _step(opt, params, state, target, memory, slot_mask)
    return params


def test_omega_mask_trains_only_omega():
    p0 = _stage0()
    mem = _push(T.new_memory(p0), p0, 0)
    p1 = _init_stage(p0, 1)
    opt = T.masked_optimizer(optax.adam(1e-2), p1, "omega")
    p1b = _train(p1, mem, opt)
    assert not np.allclose(p1b["omega"]["w"], p1["omega"]["w"])
    for name in ("phi", "decoder", "psi", "B"):
        assert _tree_equal(p1b[name], p1[name]), name
    # And the old task is still solved exactly as before.
    obs = _obs(seed=11)
    np.testing.assert_allclose(_q_all[9](p1b, mem, obs)[0], _q(p0, obs, 0), rtol=1e-5, atol=1e-6)


def test_slot_update_mask_freezes_inactive_slots():
    p0 = _stage0()
    mem = _push(T.new_memory(p0), p0, 0)
    p1 = _init_stage(p0, 1)
    for train_old_heads, heads_moving in ((True, [True, True, False]), (False, [False, True, False])):
        mask = T.slot_update_mask(p1, mem, train_old_heads=train_old_heads)
        p1b = _train(p1, mem, ADAM, mask)
        for i, moving in enumerate(heads_moving):
            assert (not np.allclose(p1b["psi"]["w2"][i], p1["psi"]["w2"][i])) == moving, (i, moving)
        assert not np.allclose(p1b["B"]["w"][0], p1["B"]["w"][0])  # B^0 fitted (Eq. 11)
        np.testing.assert_array_equal(p1b["B"]["w"][1:], p1["B"]["w"][1:])  # B^k = I, unused slots
        assert not _tree_equal(p1b["phi"], p1["phi"])
        assert not np.allclose(p1b["omega"]["w"], p1["omega"]["w"])


def test_feature_regression_inputs():
    p0 = _stage0()
    mem = _push(T.new_memory(p0), p0, 0)
    p1 = _init_stage(p0, 1)
    for obs in (_obs(n=3, seed=12), _obs(n=3, seed=13, lead=(K,))):
        phi_old, phi_k = T.feature_regression_inputs(MODEL, p1, mem, obs)
        assert phi_old.shape == phi_k.shape == (3, K, D)
        np.testing.assert_allclose(phi_old[:, 0], phi_k[:, 0], rtol=1e-5, atol=1e-6)  # φ unchanged
        per = jax.vmap(L.feature_regression_loss, (0, 0, None, None))(
            phi_old, phi_k, p1["B"]["w"], mem.mask.astype(jnp.float32)
        )
        np.testing.assert_allclose(per, 0.0, atol=1e-10)


def test_trainable_masks():
    p0 = _stage0()
    m = T.trainable_mask(p0, "omega")
    assert m["omega"]["w"] and not m["psi"]["w1"] and not m["phi"]["fc"]["kernel"]
    m = T.trainable_mask(p0, "omega_psi")
    assert m["omega"]["w"] and m["psi"]["w2"] and not m["B"]["w"] and not m["decoder"]["fc"]["bias"]
    m = T.trainable_mask(p0, "psi")
    assert m["psi"]["w2"] and not m["omega"]["w"]
    assert all(jax.tree_util.tree_leaves(T.trainable_mask(p0, "all")))
    m = T.trainable_mask(p0, "fix_phi")
    assert not any(jax.tree_util.tree_leaves(m["phi"])) and m["psi"]["w1"]
    with pytest.raises(ValueError):
        T.trainable_mask(p0, "bogus")

    dqn = nets.DQNNetwork(conv_features=(4, 8, 8), conv_padding="SAME", feature_dim=D)
    obs = _obs(n=2)
    pd = jax.jit(dqn.init)(jax.random.key(0, impl="rbg"), obs)["params"]
    m = T.trainable_mask(pd, "fix_features")  # DQN-FixFeature
    assert [m["phi"][f"conv_{i}"]["kernel"] for i in range(3)] == [False] * 3
    assert m["phi"]["fc"]["kernel"] and m["q"]["kernel"]
    assert T.trainable_labels(pd, "fix_features")["phi"]["conv_0"]["bias"] == "freeze"

    opt = T.masked_optimizer(optax.sgd(0.1), pd, "fix_features")
    g = jax.jit(jax.grad(lambda p: jnp.sum(dqn.apply({"params": p}, obs) ** 2)))(pd)
    u, _ = opt.update(g, opt.init(pd), pd)
    assert all(
        float(jnp.abs(x).max()) == 0.0 for i in range(3) for x in jax.tree_util.tree_leaves(u["phi"][f"conv_{i}"])
    )
    assert float(jnp.abs(u["q"]["kernel"]).max()) > 0.0
