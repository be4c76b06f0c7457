"""The GEMM convolutions (sfjax/kernels/conv.py, sfjax/agent/layers.py) are the Flax layers they replace."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfjax.agent import layers
from sfjax.kernels import conv
from sfjax.agent.networks import DQNNetwork, SFNetwork
from tiers import slow_except

pytestmark = pytest.mark.kernels

CONVS = [  # (size, cin, cout, kernel, stride, padding): the paper's encoder, then odd cases
    (64, 4, 8, 8, 4, "VALID"),
    (15, 8, 16, 4, 2, "VALID"),
    (6, 16, 16, 3, 1, "VALID"),
    (16, 4, 8, 3, 2, "SAME"),
    (16, 4, 8, 4, 2, "SAME"),
    (7, 3, 5, 3, 1, "SAME"),
    (9, 2, 3, 2, 3, "SAME"),
]
DECONVS = [  # the paper's decoder layer (4x4 / 2, SAME), and the other shapes the code allows
    (2, 16, 8, 4, 2, "SAME"),
    (8, 8, 4, 4, 2, "SAME"),
    (5, 3, 2, 4, 2, "VALID"),
    (3, 3, 2, 2, 2, "SAME"),
    (4, 3, 2, 6, 2, "SAME"),
    (4, 3, 2, 3, 1, "SAME"),
]
# The default run's shapes for the slower checks: the paper's layer, a VALID one and an odd SAME one
# (the rest under -m slow).
DECONVS_ALL = DECONVS + [(7, 3, 2, 4, 2, "SAME")]
DECONVS_DEFAULT = slow_except(DECONVS_ALL, keep=(0, 2, 6))


def _check(ref, new, x):
    params = ref.init(jax.random.PRNGKey(1), x)
    # Outputs.
    a, b = ref.apply(params, x), new.apply(params, x)
    assert a.shape == b.shape
    np.testing.assert_allclose(b, a, atol=2e-5, rtol=1e-5)
    # Gradients w.r.t. the parameters and the input, of a loss that weighs every output.
    w = jax.random.normal(jax.random.PRNGKey(2), a.shape)
    loss = lambda m: lambda p, x: jnp.sum(m.apply(p, x) * w)
    ga = jax.grad(loss(ref), argnums=(0, 1))(params, x)
    gb = jax.grad(loss(new), argnums=(0, 1))(params, x)
    for u, v in zip(jax.tree_util.tree_leaves(ga), jax.tree_util.tree_leaves(gb)):
        np.testing.assert_allclose(v, u, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("size,cin,cout,k,s,pad", CONVS)
def test_matmul_conv_is_nn_conv(size, cin, cout, k, s, pad):
    x = jax.random.normal(jax.random.PRNGKey(0), (2, size, size, cin))
    _check(nn.Conv(cout, (k, k), (s, s), padding=pad), layers.MatmulConv(cout, (k, k), (s, s), pad), x)


@pytest.mark.parametrize("size,cin,cout,k,s", [(64, 4, 8, 8, 4), (15, 8, 16, 4, 2), (13, 3, 2, 4, 2)])
def test_strided_conv_folded_to_depth_is_the_patch_form(size, cin, cout, k, s):
    """conv2d runs k % s == 0 strides as a stride-1 conv on the input folded s x s into channels
    (the paper's 8x8 / 4, 4x4 / 2); it equals the direct k x k patch product, a cropped row included
    (15 and 13 leave rows the VALID conv never reads)."""
    x = jax.random.normal(jax.random.PRNGKey(0), (2, size, size, cin))
    kern = jax.random.normal(jax.random.PRNGKey(1), (k, k, cin, cout))
    ho = (size - k) // s + 1
    patches = jnp.stack(
        [
            jnp.stack([x[:, dy : dy + s * (ho - 1) + 1 : s, dx : dx + s * (ho - 1) + 1 : s] for dx in range(k)], 3)
            for dy in range(k)
        ],
        3,
    )
    direct = jnp.einsum("bhwyxc,yxco->bhwo", patches, kern)
    folded = conv.conv2d(x, kern, (s, s), "VALID")
    assert folded.shape == direct.shape == (2, ho, ho, cout)
    np.testing.assert_allclose(folded, direct, atol=1e-4, rtol=1e-5)
    jaxpr = str(jax.make_jaxpr(lambda x: conv.conv2d(x, kern, (s, s), "VALID"))(x))
    hc = ((ho - 1) * s + k) // s
    assert f"f32[2,{hc},{hc},{s * s * cin}]" in jaxpr  # the folded input: the space-to-depth path ran


@pytest.mark.parametrize("impl", ["matmul", "implicit"])
@pytest.mark.parametrize("size,cin,cout,k,s,pad", DECONVS_DEFAULT)
def test_gemm_conv_transposes_are_nn_conv_transpose(size, cin, cout, k, s, pad, impl):
    x = jax.random.normal(jax.random.PRNGKey(0), (2, size, size, cin))
    _check(
        nn.ConvTranspose(cout, (k, k), (s, s), padding=pad),
        layers.conv_transpose_layer(impl)(cout, (k, k), (s, s), pad),
        x,
    )


def test_bad_shapes_are_refused():
    x = jnp.zeros((1, 8, 8, 2))
    with pytest.raises(ValueError, match="kernel % stride"):
        conv.conv_transpose2d(x, jnp.zeros((3, 3, 2, 2)), (2, 2), "SAME")
    with pytest.raises(ValueError, match="smaller than the kernel"):
        conv.conv2d(jnp.zeros((1, 3, 3, 2)), jnp.zeros((4, 4, 2, 2)), (1, 1), "VALID")
    with pytest.raises(ValueError, match="conv_impl"):
        layers.conv_layer("cudnn")


SMALL = dict(
    obs_shape=(16, 16, 4),
    conv_features=(8, 8, 8),
    conv_kernels=(4, 3, 3),
    conv_strides=(2, 2, 1),
    conv_padding="SAME",
    feature_dim=16,
    decoder_widths=(16, 8),
    sf_hidden=16,
    num_tasks=2,
)


@pytest.mark.parametrize("impl", ["matmul", "implicit"])
@pytest.mark.parametrize("upsample", ["deconv", "resize_conv"])
def test_networks_same_params_same_values(upsample, impl):
    """Switching network.conv_impl keeps the parameter tree and every output."""
    obs = jax.random.randint(jax.random.PRNGKey(0), (3, 16, 16, 4), 0, 256).astype(jnp.uint8)
    xla = SFNetwork(upsample=upsample, conv_impl="xla", **SMALL)
    mm = SFNetwork(upsample=upsample, conv_impl=impl, **SMALL)
    params = xla.init(jax.random.PRNGKey(1), obs)
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(mm.init(jax.random.PRNGKey(1), obs))
    a, b = xla.apply(params, obs), mm.apply(params, obs)
    for key in a:
        np.testing.assert_allclose(b[key], a[key], atol=1e-4, rtol=1e-4, err_msg=key)
    dqn = dict(
        conv_features=(8, 8, 8), conv_kernels=(4, 3, 3), conv_strides=(2, 2, 1), conv_padding="SAME", feature_dim=16
    )
    p = DQNNetwork(**dqn).init(jax.random.PRNGKey(1), obs)
    np.testing.assert_allclose(
        DQNNetwork(conv_impl="matmul", **dqn).apply(p, obs), DQNNetwork(**dqn).apply(p, obs), atol=1e-4, rtol=1e-4
    )


def test_vmapped_seeds_match_one_by_one():
    """The reason for the GEMM form: per-seed weights under vmap. Same values as a loop."""
    obs = jax.random.randint(jax.random.PRNGKey(0), (2, 16, 16, 4), 0, 256).astype(jnp.uint8)
    net = SFNetwork(conv_impl="matmul", **SMALL)
    params = jax.vmap(lambda r: net.init(r, obs))(jax.random.split(jax.random.PRNGKey(1), 3))
    f = lambda p: net.apply(p, obs)["s_hat"]
    batched = jax.jit(jax.vmap(f))(params)
    for i in range(3):
        one = f(jax.tree_util.tree_map(lambda x: x[i], params))
        np.testing.assert_allclose(batched[i], one, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("shape,s", [((4, 4, 3, 5), 2), ((6, 6, 2, 3), 2), ((3, 3, 2, 4), 1), ((4, 2, 3, 2), 2)])
def test_gemm_orders_are_permutations_with_inverses(shape, s):
    """taps_order / blocks_order move every kernel entry once (no entry lost or repeated), and
    taps_to_hwio / blocks_to_hwio undo them."""
    k = jnp.arange(np.prod(shape), dtype=jnp.float32).reshape(shape)
    for order, back in (
        (conv.taps_order, conv.taps_to_hwio),
        (conv.blocks_order, lambda w: conv.blocks_to_hwio(w, (s, s))),
    ):
        w = order(k, (s, s))
        assert sorted(np.asarray(w).ravel().tolist()) == list(range(int(np.prod(shape))))
        np.testing.assert_array_equal(back(w), k)
        if s > 1:  # kernel_to_hwio tells the layout by the shapes (a stride-1 block order keeps them)
            np.testing.assert_array_equal(conv.kernel_to_hwio(w, k.shape), k)
    assert conv.kernel_to_hwio(k, k.shape) is k
    with pytest.raises(ValueError, match="no GEMM layout"):
        conv.kernel_to_hwio(k.reshape(-1), k.shape)


@pytest.mark.parametrize("impl", ["matmul", "implicit"])
def test_gemm_kernel_layout_is_the_same_network(impl):
    """network.kernel_layout=gemm: every deconv kernel is its hwio draw in GEMM order, so the
    network computes the same outputs, and its gradients are the hwio gradients in that order."""
    obs = jax.random.randint(jax.random.PRNGKey(0), (3, 16, 16, 4), 0, 256).astype(jnp.uint8)
    hwio = SFNetwork(conv_impl=impl, **SMALL)
    gemm = SFNetwork(conv_impl=impl, kernel_layout="gemm", **SMALL)
    ph, pg = hwio.init(jax.random.PRNGKey(1), obs), gemm.init(jax.random.PRNGKey(1), obs)
    dec_h, dec_g = ph["params"]["decoder"], pg["params"]["decoder"]
    changed = [n for n in dec_h if n.startswith("up_") and dec_g[n]["kernel"].shape != dec_h[n]["kernel"].shape]
    # matmul: every deconv in tap order; implicit: the 2x2 / 4x4 inputs in tap order, 8x8 in block order
    assert changed == ["up_0", "up_1", "up_2"], changed
    if impl == "implicit":
        assert dec_g["up_2"]["kernel"].ndim == 4 and dec_g["up_1"]["kernel"].ndim == 6
    for n in changed:
        np.testing.assert_array_equal(
            conv.kernel_to_hwio(dec_g[n]["kernel"], dec_h[n]["kernel"].shape), dec_h[n]["kernel"]
        )
    a, b = hwio.apply(ph, obs), gemm.apply(pg, obs)
    for key in a:
        np.testing.assert_allclose(b[key], a[key], atol=1e-5, rtol=1e-5, err_msg=key)
    w = jax.random.normal(jax.random.PRNGKey(2), a["s_hat"].shape)
    grad = lambda net, p: jax.grad(lambda p: jnp.sum(net.apply(p, obs)["s_hat"] * w))(p)["params"]["decoder"]
    gh, gg = grad(hwio, ph), grad(gemm, pg)
    for n in gh:
        for leaf in gh[n]:
            ref = gh[n][leaf]
            got = conv.kernel_to_hwio(gg[n][leaf], ref.shape) if leaf == "kernel" and n in changed else gg[n][leaf]
            np.testing.assert_allclose(got, ref, atol=1e-4, rtol=1e-4, err_msg=f"{n}/{leaf}")
