"""Shapes, dtypes and parameter layouts of the Fig. 3 networks, at tiny widths on CPU."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfjax.agent import networks as nets

B = 2
TINY = dict(
    conv_features=(4, 8, 8), conv_padding="SAME", feature_dim=8, decoder_widths=(8, 8, 8), sf_hidden=8, num_tasks=2
)


def _obs(shape, kind, seed=0):
    rng = np.random.default_rng(seed)
    if kind == "uint8":
        return jnp.asarray(rng.integers(0, 256, (B,) + shape), jnp.uint8)
    return jnp.asarray(rng.uniform(0.0, 5.0, (B,) + shape), jnp.float32)


def _key(seed=0):
    # The "rbg" PRNG compiles several times faster than threefry on XLA:CPU; init only.
    return jax.random.key(seed, impl="rbg")


def _all_dtypes(tree):
    return {x.dtype for x in jax.tree_util.tree_leaves(tree)}


@functools.lru_cache(maxsize=None)
def _params(upsample, obs_shape, kind, extra):
    # The parameter tree does not depend on the compute dtype, so one (jitted) init serves both.
    model = nets.SFNetwork(obs_shape=obs_shape, upsample=upsample, **dict(TINY, **dict(extra)))
    obs = _obs(obs_shape, kind)
    return jax.jit(model.init)(_key(), obs)["params"], obs


def _init(upsample, dtype_name, obs_shape=(16, 16, 4), kind="uint8", **extra):
    model = nets.SFNetwork(obs_shape=obs_shape, upsample=upsample, dtype=jnp.dtype(dtype_name), **dict(TINY, **extra))
    params, obs = _params(upsample, obs_shape, kind, tuple(sorted(extra.items())))
    return model, params, obs


@pytest.mark.parametrize("upsample", ["deconv", "resize_conv"])
@pytest.mark.parametrize("dtype_name", ["float32", "bfloat16"])
def test_sf_network_shapes_and_dtypes(upsample, dtype_name):
    model, params, obs = _init(upsample, dtype_name)
    dtype = jnp.dtype(dtype_name)
    assert _all_dtypes(params) == {jnp.dtype(jnp.float32)}  # params fp32 even for bf16 compute
    assert set(params) == {"phi", "decoder", "omega", "psi", "B"}
    assert set(params["phi"]) == {"conv_0", "conv_1", "conv_2", "fc"}
    assert set(params["decoder"]) == {"fc", "up_0", "up_1", "up_2", "up_3"}
    out = jax.jit(model.apply)({"params": params}, obs)
    d, A, K = 8, 4, 2
    assert out["phi"].shape == (B, d) and out["phi"].dtype == dtype
    assert out["s_hat"].shape == obs.shape and out["s_hat"].dtype == dtype
    assert out["psi"].shape == (B, K, A, d) and out["psi"].dtype == dtype
    assert out["B_phi"].shape == (B, K, d) and out["B_phi"].dtype == jnp.float32
    assert out["reward"].shape == (B,) and out["reward"].dtype == jnp.float32
    assert out["q"].shape == (B, A) and out["q"].dtype == jnp.float32


def test_methods_agree():
    model, params, obs = _init("resize_conv", "float32")

    @jax.jit
    def run(params, obs, h):
        v = {"params": params}
        phi = model.apply(v, obs, method=model.phi)
        two = jnp.stack([phi, 2 * phi], 1)
        return dict(
            phi=phi,
            psi_all=model.apply(v, phi, method=model.psi_all),
            psi1=model.apply(v, phi, 1, method=model.psi),
            psi_traced=model.apply(v, phi, h, method=model.psi),
            q1=model.apply(v, obs, 1, method=model.q),
            r=model.apply(v, phi, method=model.reward),
            b_phi=model.apply(v, phi, method=model.map_features),
            s_hat=model.apply(v, phi, method=model.decode),
            psi_two=model.apply(v, two, method=model.psi_all),  # per-head inputs (Eq. 9)
            psi_2phi=model.apply(v, 2 * phi, 1, method=model.psi),
        )

    o = run(params, obs, jnp.int32(1))
    close = functools.partial(np.testing.assert_allclose, rtol=1e-5, atol=1e-6)
    close(o["psi1"], o["psi_all"][:, 1])
    close(o["psi_traced"], o["psi1"])
    close(o["q1"], jnp.einsum("bad,d->ba", o["psi1"], params["omega"]["w"]))
    close(o["r"], o["phi"] @ params["omega"]["w"])
    # B starts as the identity in every slot.
    np.testing.assert_array_equal(params["B"]["w"], np.broadcast_to(np.eye(8), (2, 8, 8)))
    close(o["b_phi"], jnp.stack([o["phi"], o["phi"]], 1))
    assert o["s_hat"].shape == obs.shape
    close(o["psi_two"][:, 1], o["psi_2phi"])


def test_psi_does_not_backprop_into_phi():
    model, params, obs = _init("resize_conv", "float32")
    loss = lambda p: jnp.sum(model.apply({"params": p}, obs, 0, method=model.q) ** 2)
    g = jax.jit(jax.grad(loss))(params)
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree_util.tree_leaves(g["phi"]))
    assert float(jnp.abs(g["psi"]["w2"]).max()) > 0.0


@pytest.mark.parametrize("dtype_name", ["float32", "bfloat16"])
def test_phi_norm_gives_unit_features_in_fp32(dtype_name):
    """agent.phi_norm=l2 (SFNetwork.phi_norm): φ = u / ||u|| of the encoder's output u, in fp32,
    with the same parameters as without it; ψ, R̂ and the decoder then read that φ."""
    model, params, obs = _init("resize_conv", dtype_name)
    normed = model.clone(phi_norm=True)
    u = model.apply({"params": params}, obs, method=model.phi).astype(jnp.float32)
    phi = normed.apply({"params": params}, obs, method=normed.phi)
    assert phi.dtype == jnp.float32
    np.testing.assert_allclose(np.linalg.norm(np.asarray(phi), axis=-1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(phi, u / jnp.linalg.norm(u, axis=-1, keepdims=True), rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(
        normed.apply({"params": params}, phi, method=normed.reward), phi @ params["omega"]["w"], rtol=1e-5
    )
    assert float(jnp.abs(nets.unit_norm(jnp.zeros((1, 4)))).max()) == 0.0  # no NaN at φ = 0


@pytest.mark.parametrize("obs_shape,kind", [((16, 16, 12), "uint8"), ((16, 16, 4), "float32")])
def test_rgb_and_depth_observations(obs_shape, kind):
    model, params, obs = _init("resize_conv", "float32", obs_shape, kind)
    v = {"params": params}
    s_hat = jax.jit(lambda o: model.apply(v, model.apply(v, o, method=model.phi), method=model.decode))(obs)
    assert s_hat.shape == obs.shape  # output channels = observation channels
    target = model.apply({}, obs, method=model.recon_target)
    assert target.dtype == jnp.float32
    if kind == "uint8":
        np.testing.assert_allclose(target, np.asarray(obs, np.float32) / 255.0, rtol=1e-6)
    else:
        np.testing.assert_allclose(target, np.asarray(obs) / 5.0, rtol=1e-6)


def test_preprocess_depth_scale():
    x = jnp.array([[[[5.0]]]], jnp.float32)
    assert float(nets.preprocess_obs(x)[0, 0, 0, 0]) == pytest.approx(1.0)
    assert float(nets.preprocess_obs(x, depth_scale=0.1)[0, 0, 0, 0]) == pytest.approx(0.5)
    u = jnp.array([[[[255]]]], jnp.uint8)
    y = nets.preprocess_obs(u, dtype=jnp.bfloat16)
    assert y.dtype == jnp.bfloat16 and float(y[0, 0, 0, 0]) == 1.0


def test_32x32_five_upsampling_layers_deconv():
    # 5 up-sampling layers as in the paper (4 widths + the output layer): 1x1 -> 32x32.
    model, params, obs = _init("deconv", "float32", (32, 32, 4), "uint8", decoder_widths=(8, 8, 8, 8))
    assert len(params["decoder"]) == 6
    v = {"params": params}
    s_hat = jax.jit(lambda o: model.apply(v, model.apply(v, o, method=model.phi), method=model.decode))(obs)
    assert s_hat.shape == obs.shape


def test_decoder_rejects_indivisible_frame():
    dec = nets.Decoder(out_shape=(16, 16, 4), widths=(8, 8, 8, 8))  # needs 32 | H
    with pytest.raises(ValueError):
        dec.init(_key(), jnp.zeros((1, 8)))


def test_paper_sized_layout():
    """The default config is Fig. 3 at 64x64x4 (shapes only, nothing computed)."""
    model = nets.SFNetwork()
    obs = jax.ShapeDtypeStruct((1, 64, 64, 4), jnp.uint8)
    p = jax.eval_shape(model.init, jax.random.PRNGKey(0), obs)["params"]
    assert p["phi"]["conv_0"]["kernel"].shape == (8, 8, 4, 32)
    assert p["phi"]["conv_1"]["kernel"].shape == (4, 4, 32, 64)
    assert p["phi"]["conv_2"]["kernel"].shape == (3, 3, 64, 64)
    assert p["phi"]["fc"]["kernel"].shape == (4 * 4 * 64, 512)  # VALID: 64 -> 15 -> 6 -> 4
    assert p["decoder"]["fc"]["kernel"].shape == (512, 2 * 2 * 512)
    assert [p["decoder"][f"up_{i}"]["kernel"].shape[-1] for i in range(5)] == [512, 256, 128, 64, 4]
    assert p["decoder"]["up_0"]["kernel"].shape[:2] == (4, 4)
    assert p["psi"]["w2"].shape == (1, 512, 4 * 512)
    assert p["omega"]["w"].shape == (512,)
    assert p["B"]["w"].shape == (1, 512, 512)


@pytest.mark.parametrize("cls,head", [(nets.DQNNetwork, "q"), (nets.SupervisedNetwork, "logits")])
@pytest.mark.parametrize("dtype_name", ["float32", "bfloat16"])
def test_baselines(cls, head, dtype_name):
    model = cls(conv_features=(4, 8, 8), conv_padding="SAME", feature_dim=8, dtype=jnp.dtype(dtype_name))
    obs = _obs((16, 16, 4), "uint8")
    params = jax.jit(model.init)(_key(), obs)["params"]
    assert set(params) == {"phi", head}
    assert set(params["phi"]) == {"conv_0", "conv_1", "conv_2", "fc"}
    assert _all_dtypes(params) == {jnp.dtype(jnp.float32)}
    out = jax.jit(model.apply)({"params": params}, obs)
    assert out.shape == (B, 4) and out.dtype == jnp.float32
