"""The decoder's deconvolutions as one chain of kernels (sfjax/kernels/implicit_chain.py), run in
Pallas' interpreter on the CPU against the same layers one at a time (conv.conv_transpose2d_implicit)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfjax.kernels import implicit_chain as ic
from sfjax.agent import networks

pytestmark = pytest.mark.kernels


def _layers(key, b, h, widths, dtype=jnp.float32):
    ks = jax.random.split(key, 2 * len(widths))
    x = jax.nn.relu(jax.random.normal(ks[0], (b, h, h, widths[0]))).astype(dtype)
    kern = [
        (0.2 * jax.random.normal(ks[1 + i], (2, 2, widths[i], 4 * widths[i + 1]))).astype(dtype)
        for i in range(len(widths) - 1)
    ]
    bias = [
        (0.1 * jax.random.normal(ks[len(widths) + i], (widths[i + 1],))).astype(dtype) for i in range(len(widths) - 1)
    ]
    return x, kern, bias


def _value_and_grads(impl, x, kern, bias, relu_input=False):
    def f(x, k, b):
        y = ic.deconv_chain(x, k, b, impl, relu_input)
        return jnp.sum(jnp.sin(y.astype(jnp.float32)) * y), y  # a loss whose gradient varies by pixel

    (_, y), g = jax.value_and_grad(f, argnums=(0, 1, 2), has_aux=True)(x, kern, bias)
    return y, g


@pytest.mark.parametrize(
    "b,h,widths,relu_input",
    [(2, 8, (32, 16, 16, 4), False), (2, 8, (32, 16, 16, 4), True), (1, 8, (16, 32, 1), False), (2, 4, (16, 16), True)],
)
def test_chain_is_the_layers_one_at_a_time(b, h, widths, relu_input):
    """Values and every gradient (input, kernels, biases) of the interpreted kernels are the XLA
    form's, layer by layer with ReLU between: three layers, a last layer of one channel (padded to
    four inside), one of two; with the input's ReLU in the chain (its input then a pre-activation,
    half of it negative) and without."""
    x, kern, bias = _layers(jax.random.PRNGKey(0), b, h, widths)
    if relu_input:
        x = x - 0.5 * jnp.mean(x)  # negative entries, and some zeros exactly where the mask must be 0
    y_ref, g_ref = _value_and_grads("xla", x, kern, bias, relu_input)
    y, g = _value_and_grads("interpret", x, kern, bias, relu_input)
    assert y.shape == (b, h * 2 ** (len(widths) - 1), h * 2 ** (len(widths) - 1), widths[-1])
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)
    for a, r in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(g_ref)):
        assert a.shape == r.shape and np.isfinite(np.asarray(a)).all()
        np.testing.assert_allclose(a, r, rtol=1e-4, atol=1e-4 * float(jnp.abs(r).max()))


def test_the_masks_are_what_keeps_unwritten_rows_out(monkeypatch):
    """A block-form gradient's front rows and junk blocks are never written (Pallas' interpreter
    leaves them NaN): with the kernels told every row holds data, the gradients are no longer the
    reference's. So the test above checks the masks, not a lucky zero fill."""
    x, kern, bias = _layers(jax.random.PRNGKey(1), 2, 8, (16, 16, 4))
    _, g_ref = _value_and_grads("xla", x, kern, bias)
    monkeypatch.setattr(ic.Grid, "real", lambda self, r: r >= 0)
    _, g = _value_and_grads("interpret", x, kern, bias)
    bad = [
        not np.allclose(a, r, rtol=1e-3, atol=1e-3)
        for a, r in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(g_ref))
    ]
    assert any(bad)


def test_vmap_over_seeds_is_one_by_one():
    x, kern, bias = _layers(jax.random.PRNGKey(2), 2, 8, (16, 16, 4))
    xs, ks, bs = jax.tree_util.tree_map(lambda a: jnp.stack([a, 0.5 * a]), (x, kern, bias))
    f = lambda x, k, b: jnp.sum(ic.deconv_chain(x, k, b, "interpret") ** 2)
    gv = jax.vmap(jax.grad(f, argnums=(0, 1, 2)))(xs, ks, bs)
    for s in range(2):
        one = jax.tree_util.tree_map(lambda a: a[s], (xs, ks, bs))
        g1 = jax.grad(f, argnums=(0, 1, 2))(*one)
        for a, r in zip(jax.tree_util.tree_leaves(gv), jax.tree_util.tree_leaves(g1)):
            np.testing.assert_allclose(a[s], r, rtol=1e-5, atol=1e-4)


def test_bad_input_is_refused():
    x, kern, bias = _layers(jax.random.PRNGKey(3), 1, 8, (16, 16, 4))
    with pytest.raises(ValueError, match="impl"):
        ic.deconv_chain(x, kern, bias, "cuda")
    with pytest.raises(ValueError, match="layer 1"):
        ic.deconv_chain(x, [kern[0], kern[0]], bias, "xla")
    x48, kern48, bias48 = _layers(jax.random.PRNGKey(3), 1, 8, (48, 16, 4))
    with pytest.raises(ValueError, match="power of two"):
        ic.deconv_chain(x48, kern48, bias48, "xla")


def _decoder(impl, layout="gemm", widths=(32, 16, 16), out=(32, 32, 4)):
    return networks.Decoder(out_shape=out, widths=widths, conv_impl=impl, kernel_layout=layout)


@pytest.mark.parametrize("layout", ["gemm", "hwio"])
def test_decoder_chain_is_the_implicit_decoder(monkeypatch, layout):
    """conv_impl='chain' has conv_impl='implicit''s parameters (tree, shapes, initial values: a
    checkpoint of one loads in the other) and, its chain in the interpreter, its outputs and
    gradients. Here the chain is up_2 and up_3 (inputs 8x8, 16x16)."""
    phi = jax.random.normal(jax.random.PRNGKey(4), (2, 24))
    d_chain, d_impl = _decoder("chain", layout), _decoder("implicit", layout)
    p_chain, p_impl = d_chain.init(jax.random.PRNGKey(5), phi), d_impl.init(jax.random.PRNGKey(5), phi)
    assert jax.tree_util.tree_structure(p_chain) == jax.tree_util.tree_structure(p_impl)
    for a, r in zip(jax.tree_util.tree_leaves(p_chain), jax.tree_util.tree_leaves(p_impl)):
        np.testing.assert_array_equal(a, r)
    calls = []
    real = ic.deconv_chain
    monkeypatch.setattr(
        networks.implicit_chain,
        "deconv_chain",
        lambda *a, **k: calls.append(len(a[1])) or real(*a, **dict(k, impl="interpret")),
    )
    loss = lambda d: lambda p: jnp.sum(jnp.sin(d.apply(p, phi)))
    g_chain, g_impl = jax.grad(loss(d_chain))(p_chain), jax.grad(loss(d_impl))(p_impl)
    assert calls == [2]  # one chain of two layers
    np.testing.assert_allclose(d_chain.apply(p_chain, phi), d_impl.apply(p_impl, phi), rtol=1e-5, atol=1e-5)
    for a, r in zip(jax.tree_util.tree_leaves(g_chain), jax.tree_util.tree_leaves(g_impl)):
        np.testing.assert_allclose(a, r, rtol=1e-4, atol=1e-5)


def test_decoder_without_a_fitting_run_takes_the_layers_one_by_one():
    """Widths the kernels cannot take unpadded (48) or a run of one layer: no chain, and the same
    decoder as conv_impl='implicit'."""
    phi = jnp.ones((1, 8))
    for widths, out in [((32, 48, 16), (32, 32, 4)), ((32, 16), (16, 16, 4))]:
        d = _decoder("chain", widths=widths, out=out)
        x_shape = (1, out[0] // 2 ** (len(widths) + 1), out[1] // 2 ** (len(widths) + 1), widths[0])
        assert d._chain_start(x_shape, list(widths) + [out[-1]]) is None
        p = d.init(jax.random.PRNGKey(0), phi)
        np.testing.assert_allclose(d.apply(p, phi), _decoder("implicit", widths=widths, out=out).apply(p, phi))
    d = _decoder("chain")
    assert d._chain_start((1, 2, 2, 32), [32, 16, 16, 4]) == 2  # paper-like: from the 8x8 input on


def test_the_paper_chain_lowers_to_triton():
    """No GPU here, but Pallas' Triton lowering runs at export time: the paper decoder's chain
    (8x8x256 -> 64x64x4, bf16, 2 vmapped seeds) with its gradient has 9 kernels: a forward, a dx and
    a dw for each of its three layers, the scatters of the epilogues included."""
    from jax import export

    widths = (256, 128, 64, 4)
    x = jax.ShapeDtypeStruct((2, 4, 8, 8, 256), jnp.bfloat16)
    ks = tuple(jax.ShapeDtypeStruct((2, 2, 2, widths[i], 4 * widths[i + 1]), jnp.bfloat16) for i in range(3))
    bs = tuple(jax.ShapeDtypeStruct((2, widths[i + 1]), jnp.bfloat16) for i in range(3))
    loss = lambda x, k, b: jnp.sum(ic.deconv_chain(x, k, b, "pallas").astype(jnp.float32))
    f = jax.jit(jax.vmap(jax.value_and_grad(loss, argnums=(0, 1, 2))))
    target = "__gpu$xla.gpu.triton"
    exp = export.export(f, platforms=["cuda"], disabled_checks=[export.DisabledSafetyCheck.custom_call(target)])(
        x, ks, bs
    )
    assert exp.mlir_module().count(f"custom_call @{target}(") == 9
