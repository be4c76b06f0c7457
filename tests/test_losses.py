"""Each loss against a hand computation (2-dim features, 2 actions), gradients, no retracing."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfjax.agent import losses as L

f32 = lambda x: jnp.asarray(x, jnp.float32)

# One transition: d = 2 features, A = 2 actions.
PHI_TM1 = f32([1.0, 0.0])
PHI_T = f32([0.5, 2.0])
PSI_TM1 = f32([[0.2, 0.3], [1.0, 1.0]])
PSI_TARGET_T = f32([[1.0, 0.0], [0.0, 1.0]])
OMEGA = f32([1.0, 2.0])  # Q_target(s_t) = [1, 2] -> a* = 1, ψ⁻(s_t, a*) = [0, 1]
A_TM1 = jnp.int32(1)  # ψ(s_tm1, a_tm1) = [1, 1]
G = f32(0.9)


def test_q_from_sf_and_old_task():
    np.testing.assert_allclose(L.q_from_sf(PSI_TM1, OMEGA), [0.8, 3.0], rtol=1e-6)
    B = f32([[0.0, 1.0], [1.0, 0.0]])  # swaps the two features
    # Eq. 8: (B ψ)ᵀω: rows become [0.3, 0.2], [1, 1] -> [0.7, 3].
    np.testing.assert_allclose(L.q_old_task(PSI_TM1, B, OMEGA), [0.7, 3.0], rtol=1e-6)
    # Eq. 9: ψ already evaluated at B φ -> plain ψᵀω.
    np.testing.assert_allclose(L.q_old_task(PSI_TM1, None, OMEGA), [0.8, 3.0], rtol=1e-6)


def test_sf_td_loss_hand_values():
    loss = functools.partial(L.sf_td_loss, PHI_TM1, A_TM1)
    # target = φ_t + 0.9 [0, 1] = [0.5, 2.9]; td = [-0.5, 1.9]; sum sq = 3.86.
    assert float(loss(G, PHI_T, PSI_TM1, PSI_TARGET_T, OMEGA)) == pytest.approx(3.86, rel=1e-6)
    assert float(loss(G, PHI_T, PSI_TM1, PSI_TARGET_T, OMEGA, reduction="mean")) == pytest.approx(1.93, rel=1e-6)
    # Terminal: target = φ_t = [0.5, 2]; td = [-0.5, 1] -> 1.25.
    assert float(loss(f32(0.0), PHI_T, PSI_TM1, PSI_TARGET_T, OMEGA)) == pytest.approx(1.25)
    # Literal Eq. 6 cumulant φ_tm1: target [1, 0.9]; td [0, -0.1] -> 0.01.
    assert float(loss(G, PHI_T, PSI_TM1, PSI_TARGET_T, OMEGA, cumulant="phi_tm1")) == pytest.approx(0.01, rel=1e-5)
    # Double-SF: the online head prefers action 0 -> ψ⁻(s_t, 0) = [1, 0]; target [1.4, 2]
    # td [0.4, 1] -> 1.16.
    select = f32([[5.0, 5.0], [0.0, 0.0]])
    assert float(loss(G, PHI_T, PSI_TM1, PSI_TARGET_T, OMEGA, select)) == pytest.approx(1.16, rel=1e-6)
    with pytest.raises(ValueError):
        loss(G, PHI_T, PSI_TM1, PSI_TARGET_T, OMEGA, cumulant="nope")


def test_sf_td_loss_gradients():
    g = jax.grad(L.sf_td_loss, argnums=(0, 3, 4, 5, 6))(PHI_TM1, A_TM1, G, PHI_T, PSI_TM1, PSI_TARGET_T, OMEGA)
    g_phi_tm1, g_phi_t, g_psi, g_psi_target, g_omega = g
    for z in (g_phi_tm1, g_phi_t, g_psi_target, g_omega):
        np.testing.assert_array_equal(z, 0.0)  # target and φ are constants for Eq. 6
    # d/dψ(s, a) of Σ td² = -2 td on the taken action's row only.
    np.testing.assert_allclose(g_psi, [[0.0, 0.0], [1.0, -3.8]], rtol=1e-6)


def test_sf_td_loss_through_network_trains_psi_only():
    from sfjax.agent import networks as nets

    model = nets.SFNetwork(
        obs_shape=(16, 16, 4),
        conv_features=(4, 4, 4),
        conv_padding="SAME",
        feature_dim=4,
        decoder_widths=(4, 4, 4),
        sf_hidden=4,
        upsample="resize_conv",
    )
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.integers(0, 256, (3, 2, 16, 16, 4)), jnp.uint8)  # [s_tm1, s_t] x 3
    params = jax.jit(model.init)(jax.random.key(0, impl="rbg"), obs[:, 0])["params"]
    target_params = jax.tree_util.tree_map(lambda x: x + 0.1, params)

    def loss(p):
        phi_tm1 = model.apply({"params": p}, obs[:, 0], method=model.phi)
        phi_t = model.apply({"params": p}, obs[:, 1], method=model.phi)
        psi_tm1 = model.apply({"params": p}, phi_tm1, method=model.psi)
        psi_t = model.apply({"params": target_params}, phi_t, method=model.psi)
        a = jnp.array([0, 1, 3])
        per = jax.vmap(L.sf_td_loss, (0, 0, None, 0, 0, 0, None))(
            phi_tm1, a, f32(0.9), phi_t, psi_tm1, psi_t, p["omega"]["w"]
        )
        return per.mean()

    g = jax.jit(jax.grad(loss))(params)
    for name in ("phi", "omega", "decoder", "B"):
        assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree_util.tree_leaves(g[name])), name
    assert float(jnp.abs(g["psi"]["w2"]).max()) > 0.0
    assert float(jnp.abs(g["psi"]["w1"]).max()) > 0.0


def test_sf_transfer_td_loss():
    # Two heads; head 1 has its own ω^1 that prefers action 0 at s_t.
    psi_tm1 = jnp.stack([PSI_TM1, PSI_TM1 * 2])
    psi_target = jnp.stack([PSI_TARGET_T, PSI_TARGET_T])
    omegas = jnp.stack([OMEGA, f32([3.0, 1.0])])
    both = L.sf_transfer_td_loss(PHI_TM1, A_TM1, G, PHI_T, psi_tm1, psi_target, omegas, f32([1.0, 1.0]))
    # Head 0: 3.86 (above). Head 1: ψ(s, a=1) = [2, 2]; a^{1*} = 0 -> target [1.4, 2];
    # td [-0.6, 0] -> 0.36.
    assert float(both) == pytest.approx(3.86 + 0.36, rel=1e-6)
    only1 = L.sf_transfer_td_loss(PHI_TM1, A_TM1, G, PHI_T, psi_tm1, psi_target, omegas, f32([0.0, 1.0]))
    assert float(only1) == pytest.approx(
        float(L.sf_td_loss(PHI_TM1, A_TM1, G, PHI_T, psi_tm1[1], psi_target[1], omegas[1]))
    )
    # Double-SF selection per head.
    sel = jnp.stack([f32([[5.0, 5.0], [0.0, 0.0]])] * 2)
    dbl = L.sf_transfer_td_loss(PHI_TM1, A_TM1, G, PHI_T, psi_tm1, psi_target, omegas, f32([1.0, 0.0]), sel)
    assert float(dbl) == pytest.approx(1.16, rel=1e-6)


def test_reward_recon_loss():
    phi, omega = f32([1.0, 2.0]), f32([0.5, 0.25])  # φᵀω = 1
    s = f32([[[0.0], [1.0]]])  # [H=1, W=2, C=1]
    s_hat = jnp.zeros_like(s)
    assert float(L.reward_loss(f32(1.0), phi, omega)) == 0.0
    assert float(L.reward_loss(f32(-1.0), phi, omega)) == pytest.approx(4.0)
    assert float(L.reconstruction_loss(s, s_hat)) == pytest.approx(0.5)  # mean
    assert float(L.reconstruction_loss(s, s_hat, "sum")) == pytest.approx(1.0)
    assert float(L.reward_recon_loss(f32(-1.0), phi, omega, s, s_hat)) == pytest.approx(4.5)
    assert float(
        L.reward_recon_loss(f32(-1.0), phi, omega, s, s_hat, recon_weight=2.0, recon_reduction="sum")
    ) == pytest.approx(6.0)
    # Gradients reach φ, ω and the reconstruction (Eq. 7 trains θ_φ, θ_d, ω).
    g_phi, g_omega, g_shat = jax.grad(L.reward_recon_loss, argnums=(1, 2, 4))(f32(-1.0), phi, omega, s, s_hat)
    np.testing.assert_allclose(g_phi, [2.0, 1.0])  # -2 (r - φᵀω) ω = 4 ω
    np.testing.assert_allclose(g_omega, [4.0, 8.0])  # 4 φ
    np.testing.assert_allclose(g_shat, [[[0.0], [-1.0]]])  # -2 (s - ŝ) / 2 pixels


def test_feature_transfer_loss():
    phi_old = f32([[1.0, 2.0], [9.0, 9.0]])  # slot 1 is the current task (masked out)
    phi_k = f32([[2.0, 1.0], [0.0, 0.0]])
    B = jnp.stack([f32([[0.0, 1.0], [1.0, 0.0]]), jnp.eye(2)])  # B^0 swaps: exact fit
    mask = f32([1.0, 0.0])
    assert float(L.feature_regression_loss(phi_old, phi_k, B, mask)) == 0.0
    B_id = jnp.stack([jnp.eye(2)] * 2)
    # φ^0 - I φ^k = [-1, 1]: mean 1, sum 2.
    assert float(L.feature_regression_loss(phi_old, phi_k, B_id, mask)) == pytest.approx(1.0)
    assert float(L.feature_regression_loss(phi_old, phi_k, B_id, mask, "sum")) == pytest.approx(2.0)
    r, phi, omega = f32(-1.0), f32([1.0, 2.0]), f32([0.5, 0.25])
    s = f32([[[0.0], [1.0]]])
    total = L.feature_transfer_loss(r, phi, omega, s, jnp.zeros_like(s), phi_old, phi_k, B_id, mask, feature_weight=3.0)
    assert float(total) == pytest.approx(4.5 + 3.0)
    # The old features are frozen targets; B and φ^k get gradients.
    g_old, g_k, g_B = jax.grad(L.feature_regression_loss, argnums=(0, 1, 2))(phi_old, phi_k, B_id, mask)
    np.testing.assert_array_equal(g_old, 0.0)
    np.testing.assert_allclose(g_k, [[1.0, -1.0], [0.0, 0.0]])  # -2/d Bᵀ(t - Bφ), masked
    np.testing.assert_array_equal(g_B[1], 0.0)


def test_B_regression_recovers_linear_map():
    """Fit B^0 by SGD on Eq. 11 to features related by a known linear map."""
    d, K, n = 4, 2, 256
    rng = np.random.default_rng(0)
    M = f32(rng.normal(size=(d, d)))
    phi_k = f32(rng.normal(size=(n, d)))
    phi_old = jnp.stack([phi_k @ M.T, jnp.zeros_like(phi_k)], axis=1)  # [n, K, d]
    phi_k_old = jnp.stack([phi_k, phi_k], axis=1)
    mask = f32([1.0, 0.0])
    s = jnp.zeros((n, 2, 2, 1))
    r = jnp.zeros((n,))
    omega = jnp.zeros((d,))

    def loss(B):
        per = jax.vmap(L.feature_transfer_loss, (0, 0, None, 0, 0, 0, 0, None, None))(
            r, phi_k, omega, s, s, phi_old, phi_k_old, B, mask
        )
        return per.mean()

    @jax.jit
    def fit(B):
        step = lambda B, _: (B - 0.5 * jax.grad(loss)(B), None)
        return jax.lax.scan(step, B, None, length=500)[0]

    B = fit(jnp.stack([jnp.eye(d)] * K))
    np.testing.assert_allclose(B[0], M, atol=1e-3)
    np.testing.assert_array_equal(B[1], jnp.eye(d))  # masked slot untouched
    assert float(loss(B)) < 1e-6


def test_dqn_loss():
    q_tm1, q_t = f32([1.0, 2.0]), f32([0.5, 3.0])
    # target = 0.1 + 0.9 * 3 = 2.8; q(s, a=0) = 1 -> td = 1.8.
    sq = L.dqn_loss(q_tm1, jnp.int32(0), f32(0.1), G, q_t, huber_delta=None)
    assert float(sq) == pytest.approx(0.5 * 1.8**2, rel=1e-6)
    hub = L.dqn_loss(q_tm1, jnp.int32(0), f32(0.1), G, q_t)
    assert float(hub) == pytest.approx(1.8 - 0.5, rel=1e-6)
    small = L.dqn_loss(q_tm1, jnp.int32(1), f32(0.1), G, q_t)  # td = 0.8, quadratic zone
    assert float(small) == pytest.approx(0.5 * 0.8**2, rel=1e-6)
    # Double DQN: online prefers action 0 -> target 0.1 + 0.9 * 0.5 = 0.55; td = -0.45.
    dbl = L.dqn_loss(q_tm1, jnp.int32(0), f32(0.1), G, q_t, f32([9.0, 0.0]), huber_delta=None)
    assert float(dbl) == pytest.approx(0.5 * 0.45**2, rel=1e-5)
    terminal = L.dqn_loss(q_tm1, jnp.int32(0), f32(0.1), f32(0.0), q_t, huber_delta=None)
    assert float(terminal) == pytest.approx(0.5 * 0.9**2, rel=1e-6)
    g_t = jax.grad(L.dqn_loss, argnums=4)(q_tm1, jnp.int32(0), f32(0.1), G, q_t)
    np.testing.assert_array_equal(g_t, 0.0)


def test_supervised_loss():
    assert float(L.supervised_loss(f32([0.0, 0.0]), jnp.int32(0))) == pytest.approx(np.log(2))
    logits = f32([0.0, np.log(3.0)])  # softmax = [1/4, 3/4]
    assert float(L.supervised_loss(logits, jnp.int32(1))) == pytest.approx(-np.log(0.75), rel=1e-6)
    # bf16 logits are upcast.
    assert L.supervised_loss(logits.astype(jnp.bfloat16), jnp.int32(1)).dtype == jnp.float32


def test_rank_checks():
    with pytest.raises(AssertionError):
        L.sf_td_loss(PHI_TM1[None], A_TM1, G, PHI_T, PSI_TM1, PSI_TARGET_T, OMEGA)
    with pytest.raises(AssertionError):
        L.reward_loss(f32([1.0]), PHI_T, OMEGA)


def test_jitted_losses_do_not_retrace():
    chex.clear_trace_counter()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def batch_loss(phi_tm1, a_tm1, discount_t, phi_t, psi_tm1, psi_t, omega):
        return jax.vmap(L.sf_td_loss, (0, 0, 0, 0, 0, 0, None))(
            phi_tm1, a_tm1, discount_t, phi_t, psi_tm1, psi_t, omega
        ).mean()

    rng = np.random.default_rng(0)
    for _ in range(3):
        args = (
            f32(rng.normal(size=(5, 2))),
            jnp.asarray(rng.integers(0, 2, 5), jnp.int32),
            f32(rng.uniform(size=5)),
            f32(rng.normal(size=(5, 2))),
            f32(rng.normal(size=(5, 2, 2))),
            f32(rng.normal(size=(5, 2, 2))),
            f32(rng.normal(size=2)),
        )
        batch_loss(*args).block_until_ready()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def transfer(phi_old, phi_k, B, mask):
        return L.feature_regression_loss(phi_old, phi_k, B, mask)

    for m in ([1.0, 0.0, 0.0], [1.0, 1.0, 0.0]):  # stage change = new mask values, same shapes
        transfer(jnp.ones((3, 2)), jnp.ones((3, 2)), jnp.ones((3, 2, 2)), f32(m)).block_until_ready()
