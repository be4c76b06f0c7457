"""Convolutions as matrix products: the same layers as ``nn.Conv`` / ``nn.ConvTranspose``.

Why. The update is compute-bound in the decoder's deconvolutions, and training K seeds in one
program means ``jax.vmap`` over per-seed weights. XLA lowers a vmapped convolution with batched
*weights* to a grouped convolution (``feature_group_count=K``), which ran slower in total than
one seed alone on an H100 (shared/notes/measured.md: 8 seeds gave 480 updates/s vs 720 for one).
A matrix product with batched weights is a batched GEMM, which vmaps for free. So here

  conv:            patches (k*k strided slices of the input, no weights involved) @ kernel
  conv-transpose:  input @ kernel (every input pixel -> its k x k output taps), then the taps
                   are overlap-added into the output (pads and adds, no weights involved)

Both do exactly the FLOPs of the direct form (no zero taps) and read the parameters of the Flax
layers they replace ({'kernel': [kh, kw, cin, cout], 'bias': [cout]}, the same initialisers), so
``network.conv_impl`` can be switched on an existing checkpoint; tests/test_layers.py checks
outputs and gradients against ``nn.Conv`` / ``nn.ConvTranspose``. With ``kernel_layout='gemm'``
(``network.kernel_layout``) the transposed convs store their kernels in the order their GEMM
reads instead (``taps_order`` / ``blocks_order``; ``taps_to_hwio`` / ``blocks_to_hwio`` map
them back): the same draws and the same function, another checkpoint layout.
"""

from __future__ import annotations

from typing import Tuple

import jax
import jax.numpy as jnp

from sfjax.kernels import implicit_gemm


def _same_pads(size: int, k: int, s: int) -> Tuple[int, int]:
    """XLA's 'SAME' padding of one axis (lax.padtype_to_pads): output ceil(size / s)."""
    out = -(-size // s)
    total = max((out - 1) * s + k - size, 0)
    return total // 2, total - total // 2


def _conv_input(x, kernel, strides, padding, who):
    """Pads x as ``padding`` asks, checks it holds the kernel, and folds a strided conv with
    k % s == 0 to stride 1 (``_space_to_depth``). Returns (x, kernel, strides, ho, wo)."""
    kh, kw = kernel.shape[:2]
    sh, sw = strides
    if padding == "SAME":
        x = jnp.pad(x, ((0, 0), _same_pads(x.shape[1], kh, sh), _same_pads(x.shape[2], kw, sw), (0, 0)))
    elif padding != "VALID":
        raise ValueError(f"padding must be 'SAME' or 'VALID', got {padding!r}")
    h, w = x.shape[1:3]
    ho, wo = (h - kh) // sh + 1, (w - kw) // sw + 1
    if ho < 1 or wo < 1:
        raise ValueError(f"{who}: input {h}x{w} is smaller than the kernel {kh}x{kw}")
    if (sh > 1 or sw > 1) and kh % sh == 0 and kw % sw == 0:
        x, kernel = _space_to_depth(x[:, : (ho - 1) * sh + kh, : (wo - 1) * sw + kw], kernel, strides)
        strides = (1, 1)
    return x, kernel, strides, ho, wo


def conv2d(x: jax.Array, kernel: jax.Array, strides: Tuple[int, int], padding: str) -> jax.Array:
    """NHWC cross-correlation, as ``lax.conv_general_dilated`` (no dilation), via one GEMM."""
    x, kernel, (sh, sw), ho, wo = _conv_input(x, kernel, strides, padding, "conv2d")
    kh, kw = kernel.shape[:2]
    # patches[b, i, j, dy, dx, c] = x[b, s*i + dy, s*j + dx, c]
    rows = [x[:, dy : dy + sh * (ho - 1) + 1 : sh] for dy in range(kh)]
    patches = jnp.stack(
        [jnp.stack([r[:, :, dx : dx + sw * (wo - 1) + 1 : sw] for dx in range(kw)], 3) for r in rows], 3
    )  # [b, ho, wo, kh, kw, cin]
    return jnp.einsum("bhwyxc,yxco->bhwo", patches, kernel)


def _space_to_depth(x: jax.Array, kernel: jax.Array, strides: Tuple[int, int]):
    """A VALID strided conv with k % s == 0 (the paper's 8x8 / 4 and 4x4 / 2) as a stride-1 conv of
    (k/s) x (k/s) taps on the input folded s x s into channels: the same products and sums.
    Returns the folded (input, kernel) for that stride-1 conv.

    Why: the patch tensor of the direct form for the first layer (64x64x4 frames, 8x8 / 4) is 64
    strided slices with 4 channels (8-byte rows); the K-seed profile on an H100 showed its two
    copies at 0.63 ms of an 8.1 ms update, far below the memory bandwidth. Folded, the 2x2 patches
    are 4 slices of 64 contiguous channels. x must already be cropped to (out - 1) * s + k."""
    kh, kw, cin, cout = kernel.shape
    sh, sw = strides
    b, h, w, _ = x.shape
    # x2[b, i, j, (ry, rx, c)] = x[b, s*i + ry, s*j + rx, c]; k2[qy, qx, (ry, rx, c)] = k[s*qy + ry, s*qx + rx, c]
    x2 = x.reshape(b, h // sh, sh, w // sw, sw, cin).transpose(0, 1, 3, 2, 4, 5)
    x2 = x2.reshape(b, h // sh, w // sw, sh * sw * cin)
    k2 = kernel.reshape(kh // sh, sh, kw // sw, sw, cin, cout).transpose(0, 2, 1, 3, 4, 5)
    k2 = k2.reshape(kh // sh, kw // sw, sh * sw * cin, cout)
    return x2, k2


def _check_divisible(kernel_shape, strides):
    (kh, kw), (sh, sw) = kernel_shape[:2], strides
    if kh % sh or kw % sw:
        raise ValueError(f"conv_transpose2d needs kernel % stride == 0, got {kh}x{kw} / {sh}x{sw}")


def taps_order(kernel: jax.Array, strides: Tuple[int, int]) -> jax.Array:
    """An [kh, kw, cin, cout] kernel as the operand of ``conv_transpose2d``'s GEMM: flipped, in
    [cin, qh, qw, sh, sw, cout] (q = k/s). Taps ordered (q_y, q_x, r_y, r_x, cout): every shift
    (q_y, q_x) owns one contiguous slab of s*s*cout channels, so the overlap-add (and, in the
    backward pass, the stack of slices that is its transpose) moves whole slabs. Ordered (q_y, r_y,
    q_x, r_x) instead, the K-seed profile on an H100 showed that backward assembly at 1.1 ms of an
    8.1 ms update."""
    _check_divisible(kernel.shape, strides)
    (kh, kw, cin, cout), (sh, sw) = kernel.shape, strides
    return kernel[::-1, ::-1].reshape(kh // sh, sh, kw // sw, sw, cin, cout).transpose(4, 0, 2, 1, 3, 5)


def taps_to_hwio(taps: jax.Array) -> jax.Array:
    """The inverse of ``taps_order``."""
    cin, qh, qw, sh, sw, cout = taps.shape
    return taps.transpose(1, 3, 2, 4, 0, 5).reshape(qh * sh, qw * sw, cin, cout)[::-1, ::-1]


def blocks_order(kernel: jax.Array, strides: Tuple[int, int]) -> jax.Array:
    """An [kh, kw, cin, cout] kernel as the operand of the block form's q x q shift-sum
    (``conv_transpose2d_implicit``): [qh, qw, cin, sh*sw*cout] with
    wk[jy, jx, c, (ry, rx, o)] = flipped[ry + s*(q-1-jy), rx + s*(q-1-jx), c, o]."""
    _check_divisible(kernel.shape, strides)
    (kh, kw, cin, cout), (sh, sw) = kernel.shape, strides
    qh, qw = kh // sh, kw // sw
    wk = kernel[::-1, ::-1].reshape(qh, sh, qw, sw, cin, cout)[::-1, :, ::-1].transpose(0, 2, 4, 1, 3, 5)
    return wk.reshape(qh, qw, cin, sh * sw * cout)


def blocks_to_hwio(wk: jax.Array, strides: Tuple[int, int]) -> jax.Array:
    """The inverse of ``blocks_order``."""
    (qh, qw, cin, n), (sh, sw) = wk.shape, strides
    t = wk.reshape(qh, qw, cin, sh, sw, n // (sh * sw)).transpose(0, 3, 1, 4, 2, 5)[::-1, :, ::-1]
    return t.reshape(qh * sh, qw * sw, cin, n // (sh * sw))[::-1, ::-1]


def kernel_to_hwio(stored: jax.Array, hwio_shape=None) -> jax.Array:
    """A transposed conv's kernel as ``kernel_layout`` stores it, back in [kh, kw, cin, cout]:
    from ``taps_order`` (6-d, which names its own shape), else against ``hwio_shape``: as it is where
    the shapes agree (hwio, or a leaf no layout changes), from ``blocks_order`` where they do not
    (4-d; the strides kh/qh, kw/qw). Without ``hwio_shape`` a leaf that is not 6-d stays as it is.
    For comparing the layouts' parameters, gradients or Adam moments entry by entry. (A stride-1
    block order would keep the hwio shape and pass as it is; the decoder's deconvs all have stride 2.)"""
    if stored.ndim == 6:
        out = taps_to_hwio(stored)
    elif hwio_shape is None or stored.shape == tuple(hwio_shape):
        return stored
    elif (
        stored.ndim == 4
        and len(hwio_shape) == 4
        and hwio_shape[0] % stored.shape[0] == 0
        and hwio_shape[1] % stored.shape[1] == 0
    ):
        out = blocks_to_hwio(stored, (hwio_shape[0] // stored.shape[0], hwio_shape[1] // stored.shape[1]))
    else:
        out = None
    if out is None or (hwio_shape is not None and out.shape != tuple(hwio_shape)):
        raise ValueError(f"kernel_to_hwio: a {stored.shape} leaf is no GEMM layout of a {tuple(hwio_shape)} kernel")
    return out


def tree_to_hwio(tree, like=None):
    """``kernel_to_hwio`` over a tree (parameters, gradients, an optimizer state) against ``like``,
    the same tree in the hwio layout (its leaves' shapes are used, e.g. ``jax.eval_shape``'s); without
    ``like`` only the taps-order (6-d) leaves are put back, which is all of ``conv_impl=matmul``'s."""
    if like is None:
        return jax.tree_util.tree_map(kernel_to_hwio, tree)
    return jax.tree_util.tree_map(lambda a, b: kernel_to_hwio(a, b.shape), tree, like)


def _gemm_kernel(kernel, strides, layout, order, expect_ndim, who):
    """The GEMM operand: ``order(kernel)`` for an hwio kernel, the kernel itself for 'gemm'."""
    if layout == "hwio":
        return order(kernel, strides)
    if layout != "gemm" or kernel.ndim != expect_ndim:
        raise ValueError(
            f"{who}: layout {layout!r} with a kernel of shape {kernel.shape} (hwio: "
            f"[kh, kw, cin, cout]; gemm: the operand, rank {expect_ndim})"
        )
    return kernel


def conv_transpose2d(
    x: jax.Array, kernel: jax.Array, strides: Tuple[int, int], padding: str, layout: str = "hwio"
) -> jax.Array:
    """NHWC transposed conv, as ``lax.conv_transpose(..., transpose_kernel=False)``, via one GEMM.

    Input pixel i meets kernel tap t at output o = s*i + pa - t (pa: lax's padding before the
    dilated input). With t' = k - 1 - t (a flipped kernel) the taps land at u = s*i + t' of a
    'full' output of length s*(H-1) + k, and the result is full[o + k - 1 - pa]. Needs k % s == 0
    (the paper's 4x4 / stride 2): then t' = s*q + r, u = s*(i + q) + r, and the overlap-add is
    k/s x k/s shifted adds of [H, W, s*s*cout] slabs, then depth-to-space. ``layout='gemm'``: the
    kernel is already the GEMM's operand (``taps_order``), kept so by ``kernel_layout='gemm'``.
    """
    taps = _gemm_kernel(kernel, strides, layout, taps_order, 6, "conv_transpose2d")
    cin, qh, qw, sh, sw, cout = taps.shape
    if (sh, sw) != tuple(strides):
        raise ValueError(f"conv_transpose2d: a gemm-layout kernel of strides {(sh, sw)} used with {strides}")
    kh, kw = qh * sh, qw * sw
    b, h, w, _ = x.shape
    y = jnp.einsum("bhwc,cyxpqo->bhwyxpqo", x, taps).reshape(b, h, w, qh, qw, sh * sw * cout)
    full = None
    for a in range(qh):
        for c in range(qw):
            part = jnp.pad(y[:, :, :, a, c], ((0, 0), (a, qh - 1 - a), (c, qw - 1 - c), (0, 0)))
            full = part if full is None else full + part  # [b, h+qh-1, w+qw-1, sh*sw*cout]
    hf, wf = h + qh - 1, w + qw - 1
    full = full.reshape(b, hf, wf, sh, sw, cout).transpose(0, 1, 3, 2, 4, 5).reshape(b, hf * sh, wf * sw, cout)
    return _crop_full(full, h, w, (kh, kw), (sh, sw), padding, "conv_transpose2d")


def conv2d_implicit(
    x: jax.Array, kernel: jax.Array, strides: Tuple[int, int], padding: str, impl: str = "auto", bias=None
) -> jax.Array:
    """The same conv as ``conv2d``, as an implicit GEMM (``implicit_gemm.shift_matmul``): no patch
    tensor. A strided conv with k % s == 0 is first folded to stride 1 (``_space_to_depth``); the
    stride-1 conv of a [b, h, w, c] input is then the shift-sum over the image flattened to
    [b*h*w, c] with row stride w, whose outputs past column w - kw or row h - kh are cropped (the
    wasted products: h*w / (ho*wo), 1.14x for the paper's first layer after folding). ``bias``
    [cout]: added in the kernel, its gradient summed by XLA (``implicit_gemm.shift_matmul``). The
    kernels' tile: ``implicit_gemm.layer_tile`` (measured per paper layer)."""
    tile = implicit_gemm.layer_tile(x.shape[1:3], x.shape[-1], kernel.shape[-1], kernel.shape[:2], strides, False)
    x, kernel, strides, ho, wo = _conv_input(x, kernel, strides, padding, "conv2d_implicit")
    if strides != (1, 1):  # k % s != 0: no stride-1 form, the patch GEMM
        y = conv2d(x, kernel, strides, "VALID")
        return y if bias is None else y + bias
    b, h, w, cin = x.shape
    cout = kernel.shape[-1]
    rows = b * h * w
    flat = x.reshape(rows, cin)
    flat = jnp.pad(flat, ((0, implicit_gemm.rows_needed(kernel.shape, w, rows) - rows), (0, 0)))
    y = implicit_gemm.shift_matmul(flat, kernel, w, rows, impl, bias, tile).reshape(b, h, w, cout)
    return y[:, :ho, :wo]


def conv_transpose2d_implicit(
    x: jax.Array,
    kernel: jax.Array,
    strides: Tuple[int, int],
    padding: str,
    impl: str = "auto",
    layout: str = "hwio",
    bias=None,
) -> jax.Array:
    """The same transposed conv as ``conv_transpose2d``, in block form, as an implicit GEMM: no
    window tensor and no tap tensor. The block form: in the 'full' output of ``conv_transpose2d``
    (u = s*i + t', t' the flipped tap), cut into s x s blocks u = s*m + r, block m receives input
    i = m - d with tap t' = r + s*d for d < q = k/s, so every block reads the same q x q window of
    the input and every (window pixel, block pixel) pair is a real tap. The input padded by q - 1 a side, [b, Hp, Wp, cin], flattened with row stride Wp:
    block (m, n) = sum_{jy, jx} xp[m + jy, n + jx] @ wk[jy, jx] is ``shift_matmul`` row m*Wp + n,
    to s*s*cout channels; blocks n >= W + q - 1 (and m >= H + q - 1) are junk and cropped, then
    depth-to-space and the crop of the 'full' output as in ``conv_transpose2d``. The products
    wasted on border blocks and junk: Hp*Wp / (H*W), 1.56x at 8x8, 1.27x at 16x16, 1.13x at 32x32
    (``ImplicitConvTranspose`` keeps the tap form below ``BLOCKS_MIN_SIZE``). ``layout='gemm'``:
    the kernel is already the sum's operand (``blocks_order``). ``bias`` [cout]: added in the kernel
    (every output phase's copy of it), its gradient summed by XLA. The kernels' tile:
    ``implicit_gemm.layer_tile``."""
    wk = _gemm_kernel(kernel, strides, layout, blocks_order, 4, "conv_transpose2d_implicit")
    (qh, qw, cin, n), (sh, sw), (b, h, w, _) = wk.shape, strides, x.shape
    kh, kw, cout = qh * sh, qw * sw, n // (sh * sw)
    xp = jnp.pad(x, ((0, 0), (qh - 1, qh - 1), (qw - 1, qw - 1), (0, 0)))
    hp, wp = h + 2 * (qh - 1), w + 2 * (qw - 1)
    hb, wb = h + qh - 1, w + qw - 1
    rows = b * hp * wp
    flat = jnp.pad(xp.reshape(rows, cin), ((0, implicit_gemm.rows_needed(wk.shape, wp, rows) - rows), (0, 0)))
    bias_blocks = None if bias is None else jnp.tile(bias, sh * sw)  # channels (ry, rx, o)
    tile = implicit_gemm.layer_tile((h, w), cin, cout, (kh, kw), strides, True)
    y = implicit_gemm.shift_matmul(flat, wk, wp, rows, impl, bias_blocks, tile).reshape(b, hp, wp, sh, sw, cout)
    full = y[:, :hb, :wb].transpose(0, 1, 3, 2, 4, 5).reshape(b, hb * sh, wb * sw, cout)
    return _crop_full(full, h, w, (kh, kw), (sh, sw), padding, "conv_transpose2d_implicit")


def _crop_full(full, h, w, kernel_hw, strides, padding, who):
    """The transposed conv's output cut from its 'full' output of length s*(H-1) + k an axis:
    it starts at k - 1 - pa and is (H-1)*s + 1 + pa + pb - k + 1 long (pa, pb: lax's pads)."""

    def crop(size, k, s):
        pa, pb = _transpose_pads(k, s, padding)
        return k - 1 - pa, (size - 1) * s + 1 + pa + pb - k + 1

    (y0, ho), (x0, wo) = crop(h, kernel_hw[0], strides[0]), crop(w, kernel_hw[1], strides[1])
    if y0 < 0 or x0 < 0:
        raise ValueError(f"{who}: padding {padding!r} pads more than the kernel")
    return full[:, y0 : y0 + ho, x0 : x0 + wo]


def _transpose_pads(k: int, s: int, padding: str) -> Tuple[int, int]:
    """lax.conv_transpose's padding of the dilated input for 'SAME' / 'VALID'."""
    if padding == "SAME":
        pad_len = k + s - 2
        pad_a = k - 1 if s > k - 1 else -(-pad_len // 2)
    elif padding == "VALID":
        pad_len = k + s - 2 + max(k - s, 0)
        pad_a = k - 1
    else:
        raise ValueError(f"padding must be 'SAME' or 'VALID', got {padding!r}")
    return pad_a, pad_len - pad_a
