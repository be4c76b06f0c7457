"""The implicit-GEMM kernels (sfjax/kernels/implicit_gemm.py), run in Pallas' interpreter on the CPU,
equal the XLA reference and the Flax layers they stand for: values, both gradients, under vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfjax.kernels import conv, implicit_gemm as ig
from sfjax.agent import layers

from test_layers import CONVS, DECONVS_DEFAULT
from tiers import slow_except

pytestmark = pytest.mark.kernels


def _xw(rows, cin, n, qy, qx, stride, seed=0):
    kx, kw = jax.random.split(jax.random.PRNGKey(seed))
    x = jax.random.normal(kx, (ig.rows_needed((qy, qx), stride, rows), cin))
    return x, jax.random.normal(kw, (qy, qx, cin, n))


# (rows, cin, n, qy, qx, stride): Triton-sized widths; widths padded to 16 / a power of two;
# cin > BLOCK_K (two reduction chunks) and n > BLOCK_N (two column blocks); rows not a multiple
# of BLOCK_M; dw split over rows (130 rows: 2 splits of 2 chunks' rows; the last: 8 splits).
SHAPES = [
    (50, 16, 16, 2, 2, 5),
    (77, 20, 24, 3, 3, 7),
    (130, 128, 256, 2, 2, 10),
    (2 * ig.DW_ROWS_PER_SPLIT + 37, 16, 4, 2, 2, 34),
]


@pytest.mark.parametrize("with_bias", [False, True])
@pytest.mark.parametrize("rows,cin,n,qy,qx,stride", SHAPES)
def test_kernels_are_the_xla_sum(rows, cin, n, qy, qx, stride, with_bias):
    x, w = _xw(rows, cin, n, qy, qx, stride)
    b = jax.random.normal(jax.random.PRNGKey(4), (n,)) if with_bias else None
    ref = ig.shift_matmul(x, w, stride, rows, "xla", b)
    out = ig.shift_matmul(x, w, stride, rows, "interpret", b)
    assert out.shape == ref.shape == (rows, n)
    np.testing.assert_allclose(out, ref, atol=1e-4, rtol=1e-5)
    # the definition itself, one output row by hand
    r = rows // 2
    by_hand = sum(x[r + jy * stride + jx] @ w[jy, jx] for jy in range(qy) for jx in range(qx))
    np.testing.assert_allclose(out[r], by_hand + (0 if b is None else b), atol=1e-4, rtol=1e-5)
    # the VJP kernels (dx: flipped, transposed forward kernel; dw: split row reduction, and the
    # bias's gradient, g's column sums, from the same kernel)
    g = jax.random.normal(jax.random.PRNGKey(3), ref.shape)
    args = (x, w) if b is None else (x, w, b)
    loss = lambda impl: lambda x, w, *b: jnp.sum(ig.shift_matmul(x, w, stride, rows, impl, *b) * g)
    ga = jax.grad(loss("xla"), argnums=tuple(range(len(args))))(*args)
    gb = jax.grad(loss("interpret"), argnums=tuple(range(len(args))))(*args)
    for u, v in zip(ga, gb):
        assert u.shape == v.shape
        np.testing.assert_allclose(v, u, atol=1e-3, rtol=1e-4)
    if b is not None:
        np.testing.assert_allclose(gb[2], g.sum(0), atol=1e-3, rtol=1e-4)


@pytest.mark.parametrize("rows,cin,n,qy,qx,stride", SHAPES)
def test_dw_with_the_shifts_together_is_the_same_sum(monkeypatch, rows, cin, n, qy, qx, stride):
    """DW_SHIFTS_TOGETHER: every shift of a window of at most that many in one program (each g
    tile loaded once); windows of more keep one program per shift. The same dw, under vmap too."""
    x, w = _xw(rows, cin, n, qy, qx, stride, seed=5)
    g = jax.random.normal(jax.random.PRNGKey(6), (rows, n))
    dw_of = lambda impl: jax.grad(lambda w: jnp.sum(ig.shift_matmul(x, w, stride, rows, impl) * g))(w)
    ref = dw_of("xla")
    monkeypatch.setattr(ig, "DW_SHIFTS_TOGETHER", 4)
    calls = []
    real = ig._dw_shifts_call
    monkeypatch.setattr(ig, "_dw_shifts_call", lambda *a, **k: calls.append(a[2:4]) or real(*a, **k))
    np.testing.assert_allclose(dw_of("interpret"), ref, atol=1e-3, rtol=1e-4)
    assert calls == ([(qy, qx)] if qy * qx <= 4 else [])
    if qy * qx <= 4:  # two seeds vmapped: the grid's extra axis
        xs, gs = jnp.stack([x, 2 * x]), jnp.stack([g, -g])
        many = jax.vmap(
            lambda x, g: ig._dw_shifts_call(x, jnp.pad(g, ((1, 0), (0, 0))), qy, qx, stride, rows, True, g_off=1)
        )(xs, gs)
        np.testing.assert_allclose(many[0], ref, atol=1e-3, rtol=1e-4)
        np.testing.assert_allclose(many[1], -2 * ref, atol=2e-3, rtol=1e-4)


def test_dw_has_its_own_launch(monkeypatch):
    """DW_BLOCK_K / DW_BLOCK_N / DW_NUM_WARPS: dw's chunk, column block and warps apart from the
    forward's and dx's (0 follows BLOCK_K / BLOCK_N / NUM_WARPS): the same dw at every setting, and
    the split floor follows dw's chunk."""
    rows, cin, n, qy, qx, stride = 130, 128, 256, 2, 2, 10
    x, w = _xw(rows, cin, n, qy, qx, stride, seed=7)
    g = jax.random.normal(jax.random.PRNGKey(8), (rows, n))
    dw_of = lambda impl: jax.grad(lambda w: jnp.sum(ig.shift_matmul(x, w, stride, rows, impl) * g))(w)
    ref = dw_of("xla")
    assert ig._dw_tiles(x, g, rows, 0) == (64, 128, 64)  # the defaults follow BLOCK_K, BLOCK_N
    for k, v in (("DW_BLOCK_K", 32), ("DW_BLOCK_N", 64), ("DW_NUM_WARPS", 8)):
        monkeypatch.setattr(ig, k, v)
    assert ig._dw_tiles(x, g, rows, 0) == (32, 64, 32)
    assert (ig.BLOCK_K, ig.BLOCK_N) == (64, 128)  # the forward's and dx's unchanged
    assert ig.dw_splits(130, 1) == 4  # 130 // 32: a split may now be 32 rows (2 at BLOCK_K = 64)
    np.testing.assert_allclose(dw_of("interpret"), ref, atol=1e-3, rtol=1e-4)


def test_dw_splits_keep_programs_in_flight():
    """dw's row splits: about DW_ROWS_PER_SPLIT rows each, more where a call has few tiles (the
    encoder's conv_1: 8 tiles of 3,136 rows), never a split under BLOCK_K rows, at most
    DW_MAX_SPLITS; and the split reduction is the unsplit one (test_kernels_are_the_xla_sum)."""
    assert ig.dw_splits(3136, 8) * 8 >= ig.DW_MIN_PROGRAMS  # conv_1: was 1 split, 8 programs
    assert ig.dw_splits(2304, 9) * 9 >= ig.DW_MIN_PROGRAMS  # conv_2
    assert ig.dw_splits(6400, 64) == 6400 // ig.DW_ROWS_PER_SPLIT  # up_2: enough tiles already
    assert ig.dw_splits(50, 4) == 1 and ig.dw_splits(130, 16) == 2  # >= BLOCK_K rows a split
    assert ig.dw_splits(10**7, 1) == ig.DW_MAX_SPLITS
    assert ig.dw_splits(4133, 4) == 8


def test_vmap_over_seeds_is_one_by_one():
    """Per-seed weights under vmap: the grid gains a seed axis; same values and grads as a loop."""
    rows, stride = 40, 5
    x = jax.random.normal(jax.random.PRNGKey(0), (3, ig.rows_needed((2, 2), stride, rows), 16))
    w = jax.random.normal(jax.random.PRNGKey(1), (3, 2, 2, 16, 32))
    f = lambda x, w: jnp.sum(ig.shift_matmul(x, w, stride, rows, "interpret") ** 2)
    vals, grads = jax.vmap(jax.value_and_grad(f, argnums=(0, 1)))(x, w)
    for i in range(3):
        v, g = jax.value_and_grad(f, argnums=(0, 1))(x[i], w[i])
        np.testing.assert_allclose(vals[i], v, rtol=1e-5)
        for u, b in zip(g, grads):
            np.testing.assert_allclose(b[i], u, atol=1e-3, rtol=1e-5)


def test_bfloat16_in_float32_accumulation():
    x, w = _xw(64, 32, 16, 2, 2, 8)
    xb, wb = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    out = ig.shift_matmul(xb, wb, 8, 64, "interpret")
    assert out.dtype == jnp.bfloat16
    exact = ig.shift_matmul(xb.astype(jnp.float32), wb.astype(jnp.float32), 8, 64, "xla")
    np.testing.assert_allclose(out.astype(jnp.float32), exact, atol=0.1, rtol=1e-2)


def _same_layer(ref_op, new_op, size, cin, cout, k, s, pad):
    """new_op (in the XLA form and in the interpreted kernels) is ref_op: values and the gradients
    of the input, the kernel and a bias (added after ref_op, passed to new_op's kernels)."""
    x = jax.random.normal(jax.random.PRNGKey(0), (2, size, size, cin))
    kern = jax.random.normal(jax.random.PRNGKey(1), (k, k, cin, cout))
    bias = jax.random.normal(jax.random.PRNGKey(2), (cout,))
    loss = lambda op: lambda x, kern, bias: jnp.sum(jnp.sin(op(x, kern, bias)))
    ref = lambda x, kern, bias: ref_op(x, kern, (s, s), pad) + bias
    for impl in ("xla", "interpret"):
        new = lambda x, kern, bias: new_op(x, kern, (s, s), pad, impl, bias=bias)
        np.testing.assert_allclose(new(x, kern, bias), ref(x, kern, bias), atol=1e-4, rtol=1e-5)
        np.testing.assert_allclose(
            new_op(x, kern, (s, s), pad, impl), ref_op(x, kern, (s, s), pad), atol=1e-4, rtol=1e-5
        )
        ga = jax.grad(loss(ref), argnums=(0, 1, 2))(x, kern, bias)
        gb = jax.grad(loss(new), argnums=(0, 1, 2))(x, kern, bias)
        for u, v in zip(ga, gb):
            np.testing.assert_allclose(v, u, atol=1e-3, rtol=1e-4)


# by default the paper's layer, an even-kernel SAME one and a stride > kernel one (the rest: -m slow)
@pytest.mark.parametrize("size,cin,cout,k,s,pad", slow_except(CONVS, keep=(0, 4, 6)))
def test_implicit_conv_is_the_patch_conv(size, cin, cout, k, s, pad):
    _same_layer(conv.conv2d, conv.conv2d_implicit, size, cin, cout, k, s, pad)


@pytest.mark.parametrize("size,cin,cout,k,s,pad", DECONVS_DEFAULT)
def test_implicit_conv_transpose_is_the_tap_form(size, cin, cout, k, s, pad):
    _same_layer(conv.conv_transpose2d, conv.conv_transpose2d_implicit, size, cin, cout, k, s, pad)


def test_implicit_layer_keeps_the_tap_form_below_the_minimum_size():
    jaxpr = lambda h: str(
        jax.make_jaxpr(lambda x: layers._implicit_or_taps(x, jnp.zeros((4, 4, 2, 3)), (2, 2), "SAME"))(
            jnp.zeros((1, h, h, 2))
        )
    )
    assert "f32[1,4,4,2,2,12]" in jaxpr(4)  # the tap tensor [b, h, w, q, q, s*s*cout]
    small, big = jaxpr(layers.BLOCKS_MIN_SIZE - 1), jaxpr(layers.BLOCKS_MIN_SIZE)
    hp = layers.BLOCKS_MIN_SIZE + 2
    assert f"f32[{hp * hp},2]" not in small and f"f32[{hp * hp},2]" in big  # the flat padded image
    b = layers.BLOCKS_MIN_SIZE
    assert f"f32[1,{b},{b},2,2,12]" not in big and f"f32[1,{b - 1},{b - 1},2,2,12]" in small  # taps


def test_bad_input_is_refused():
    x, w = _xw(10, 16, 16, 2, 2, 4)
    with pytest.raises(ValueError, match="rows"):
        ig.shift_matmul(x[:-1], w, 4, 10)
    with pytest.raises(ValueError, match="impl must be one of"):
        ig.shift_matmul(x, w, 4, 10, "cuda")
    with pytest.raises(ValueError, match="does not match"):
        ig.shift_matmul(x[:, :8], w, 4, 10)
    with pytest.raises(ValueError, match="bias"):
        ig.shift_matmul(x, w, 4, 10, "xla", jnp.zeros(8))


@pytest.mark.parametrize("name,size,cin,cout,k,s,pad,transposed", ig.PAPER_LAYERS)
def test_kernels_lower_to_triton_at_the_paper_shapes(name, size, cin, cout, k, s, pad, transposed):
    """No GPU here, but Pallas' Triton lowering runs at export time: every kernel of the paper
    network's changed layers (forward, dx, dw; vmapped over 2 seeds, bf16) must pass it, Triton's
    power-of-two tile rules included. What is left to the GPU: Triton's compile and the speed."""
    from jax import export

    op = conv.conv_transpose2d_implicit if transposed else conv.conv2d_implicit
    loss = lambda x, w: jnp.sum(op(x, w, (s, s), pad, "pallas").astype(jnp.float32))
    f = jax.jit(jax.vmap(jax.value_and_grad(loss, argnums=(0, 1))))
    x = jax.ShapeDtypeStruct((2, 4, size, size, cin), jnp.bfloat16)
    w = jax.ShapeDtypeStruct((2, k, k, cin, cout), jnp.bfloat16)
    target = "__gpu$xla.gpu.triton"
    exp = export.export(f, platforms=["cuda"], disabled_checks=[export.DisabledSafetyCheck.custom_call(target)])(x, w)
    assert exp.mlir_module().count(f"custom_call @{target}(") == 3, name  # forward, dx, dw


# chain's update holds implicit's kernels and the chain: implicit alone runs under -m slow
@pytest.mark.parametrize("conv_impl", [pytest.param("implicit", marks=pytest.mark.slow), "chain"])
def test_the_trainers_update_lowers_with_the_kernels(conv_impl):
    """The whole SF-RL update of the paper network (bf16, conv_impl=implicit or chain, 2 vmapped
    seeds), exported for CUDA: ``impl='auto'`` picks the kernels by the platform lowered for, and
    every one of them passes Pallas' Triton lowering inside the update, gradients and vmap included
    (for chain: the decoder's three layers as one chain, its epilogues' scatters too)."""
    import dataclasses

    from jax import export

    import sfjax
    from sfjax.agent import trainer
    from sfjax.agent.config import AgentConfig, NetworkConfig, RunConfig

    net = dataclasses.replace(NetworkConfig(), dtype="bfloat16", conv_impl=conv_impl)
    stage = trainer.make_stage(
        dataclasses.replace(AgentConfig(), replay_capacity=256), net, RunConfig(num_envs=16), sfjax.make_env("map3"), 0
    )
    abstract = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct((2,) + a.shape, a.dtype), stage.abstract_state())
    target = "__gpu$xla.gpu.triton"
    exp = export.export(
        jax.jit(jax.vmap(stage.learner.update)),
        platforms=["cuda"],
        disabled_checks=[export.DisabledSafetyCheck.custom_call(target)],
    )(abstract)
    # 3 encoder convs x (forward, dx, dw) on s_t and on s_t+1 where they are trained, the three
    # decoder layers from 8x8 up x 3: at least the decoder's 9 and the encoder's forward passes
    assert exp.mlir_module().count(f"custom_call @{target}(") >= 12
    cpu = jax.jit(jax.vmap(stage.learner.update)).lower(abstract).as_text()
    assert "triton" not in cpu  # lowered for the CPU: the XLA form, no kernel


def test_the_tile_changes_no_value():
    """The forward and dx kernels' output tile (``shift_matmul(tile=)``, ``LAYER_TILES``) moves
    which program computes a row and how wide each dot is, not what is summed: values and
    gradients agree at every tile to float32 rounding (a backend's dot may order a wider product's
    sum differently), rows not a multiple of any of them."""
    rows, cin, n, qy, qx, stride = 200, 32, 64, 2, 2, 9
    x, w = _xw(rows, cin, n, qy, qx, stride)
    b = jax.random.normal(jax.random.PRNGKey(4), (n,))
    g = jax.random.normal(jax.random.PRNGKey(3), (rows, n))
    loss = lambda tile: lambda x, w, b: jnp.sum(ig.shift_matmul(x, w, stride, rows, "interpret", b, tile) * g)
    runs = [
        (ig.shift_matmul(x, w, stride, rows, "interpret", b, t), jax.grad(loss(t), argnums=(0, 1, 2))(x, w, b))
        for t in (None, (128, 128), (16, 32))
    ]
    for out, grads in runs[1:]:
        np.testing.assert_allclose(out, runs[0][0], atol=1e-4, rtol=1e-5)
        for u, v in zip(grads, runs[0][1]):
            np.testing.assert_allclose(u, v, atol=1e-3, rtol=1e-5)


def test_paper_layers_get_their_measured_tile(monkeypatch):
    """``layer_tile`` finds a paper layer by its shape (the layer functions pass it on to the
    kernels); other shapes, and a cleared table, get the default; a bad tile is refused."""
    assert ig.layer_tile((8, 8), 256, 128, (4, 4), (2, 2), True) == ig.LAYER_TILES["up_2"]
    assert ig.layer_tile((8, 8), 256, 128, (4, 4), (2, 2), False) is None  # a conv of that shape: not a paper layer
    assert ig.layer_tile((9, 9), 256, 128, (4, 4), (2, 2), True) is None
    seen = []
    real = ig.shift_matmul
    monkeypatch.setattr(
        ig, "shift_matmul", lambda *a, **k: seen.append(a[6] if len(a) > 6 else k.get("tile")) or real(*a, **k)
    )
    x = jnp.zeros((1, 8, 8, 256), jnp.bfloat16)
    conv.conv_transpose2d_implicit(x, jnp.zeros((4, 4, 256, 128), jnp.bfloat16), (2, 2), "SAME", "xla")
    conv.conv2d_implicit(jnp.zeros((1, 15, 15, 32)), jnp.zeros((4, 4, 32, 64)), (2, 2), "VALID", "xla")
    assert seen == [ig.LAYER_TILES["up_2"], ig.layer_tile((15, 15), 32, 64, (4, 4), (2, 2), False)]
    monkeypatch.setattr(ig, "LAYER_TILES", {})
    assert ig.layer_tile((8, 8), 256, 128, (4, 4), (2, 2), True) is None
    with pytest.raises(ValueError, match="tile must be two powers of two"):
        ig.shift_matmul(jnp.zeros((20, 16)), jnp.zeros((1, 1, 16, 16)), 1, 20, "xla", tile=(96, 128))


def test_auto_impl_sets_what_auto_calls_run(monkeypatch):
    """implicit_gemm.AUTO_IMPL: an impl='auto' call takes it when traced (None: by platform, XLA's
    reference on the CPU); an explicit impl is left alone."""
    rows, stride = 40, 5
    x = jax.random.normal(jax.random.PRNGKey(0), (ig.rows_needed((2, 2), stride, rows), 16))
    w = jax.random.normal(jax.random.PRNGKey(1), (2, 2, 16, 32))
    calls = []
    real = ig._kernels
    monkeypatch.setattr(ig, "_kernels", lambda *a, **k: calls.append(a[4]) or real(*a, **k))
    ref = ig.shift_matmul(x, w, stride, rows, "xla")
    np.testing.assert_allclose(ig.shift_matmul(x, w, stride, rows), ref, rtol=1e-5, atol=1e-5)
    monkeypatch.setattr(ig, "AUTO_IMPL", "interpret")
    np.testing.assert_allclose(ig.shift_matmul(x, w, stride, rows), ref, rtol=1e-5, atol=1e-4)
    assert True in calls  # the kernels ran, in the interpreter
    n = len(calls)
    ig.shift_matmul(x, w, stride, rows, "xla")
    assert len(calls) == n  # an explicit impl is not overridden
