"""The decoder's block-form deconvolutions as one chain whose kernels write each other's layouts.

Why. Under ``network.conv_impl=implicit`` every 4x4 / stride-2 deconvolution from 8x8 up is a
``shift_matmul`` over its input padded by one pixel and flattened (``conv.conv_transpose2d_implicit``):
it writes s*s*cout-wide *blocks*, rows (b, m, n) on the padded input's grid, and XLA then moves
them into the next layer's input (crop, depth-to-space, ReLU, pad) and, backward, moves the next
layer's dx back into block form (the same moves the other way, the ReLU's mask, the front rows
of dx's shift). On an H100 those moves were 2.33 GB of the 12.12 a 16-seed update moves
(docs/RESULTS.md, "The SF-RL update"). Here the kernels write the other
layout themselves (``implicit_gemm._forward_call``'s ``epilogue``):

  forward, layer i -> i+1   block (m, n), phase (ry, rx) is pixel (Y, X) = (2m+ry, 2n+rx) of the
                            *padded* next input: with k = 4, s = 2, 'SAME', the full output's crop
                            by one pixel and the next layer's pad by one cancel, so the block grid
                            of h+1 x w+1 blocks is exactly the next (2h+2) x (2w+2) padded input.
                            The kernel stores relu(acc) there, zero on its border ring.
  forward, last layer       the same pixels less the ring: the decoder's output image.
  backward, dx of layer i   pixel (Y, X) of layer i's padded input is block (Y // 2, X // 2), phase
                            (Y % 2, X % 2) of layer i-1's output: the kernel multiplies by the
                            ReLU's mask (layer i's input > 0: zero on the ring too) and stores into
                            layer i-1's block-form gradient, after its front rows.

A block-form gradient written so has rows no kernel writes (its front rows and the junk blocks
past the grid's h+1 x w+1): the kernels reading it mask them (``row_ok`` / ``g_ok``). Its bias's
gradient is summed by the kernel that writes it (``ToPrevBlocks.col_sums``), not read back.
Every element of a next input and of the image is written exactly once. With ``relu_input`` the
chain also takes the ReLU before its first layer: the first dx kernel applies that mask and crops
the ring (``ToInputImage``). The values are those of the per-layer form (tests/test_implicit_chain.py checks
outputs and gradients against it in Pallas' interpreter); ``impl='auto'`` takes the kernels where
the program is lowered for CUDA and elsewhere the per-layer XLA form.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Sequence, Tuple

import jax
import jax.numpy as jnp
from jax import lax

from sfjax.kernels import conv, implicit_gemm

K, S = 4, 2  # the only deconvolution the chain takes: 4x4, stride 2, 'SAME' (the paper's)


def width_fits(c: int) -> bool:
    """A channel count the kernels take without padding (Triton's tiles): a power of two >= 16."""
    return c >= implicit_gemm.MIN_WIDTH and c & (c - 1) == 0


def out_width(cout: int) -> int:
    """The last layer's output channels as the chain computes them: s*s*cp must be a power of
    two >= 16, so cp = the next power of two >= max(4, cout); the extra channels are zero and
    cropped."""
    return max(4, 1 << (cout - 1).bit_length())


def fits(widths: Sequence[int], kernel, strides, padding) -> bool:
    """Whether a run of deconvolutions (channels ``widths`` = cin, then each layer's cout) can be
    one chain: 4x4 / stride 2 / 'SAME' and every width but the last output's a power of two >= 16.
    (Which layers to chain, those from ``sfjax.agent.layers.BLOCKS_MIN_SIZE`` up, is the caller's rule.)"""
    return (
        tuple(kernel) == (K, K)
        and tuple(strides) == (S, S)
        and padding == "SAME"
        and len(widths) >= 2
        and all(width_fits(c) for c in widths[:-1])
    )


@dataclasses.dataclass(frozen=True)
class Grid:
    """One layer of the chain: input h x w (batch b) with cin channels, cout out; padded input
    hp x wp = (h+2) x (w+2) flattened to ``rows`` rows; blocks m < h+1, n < w+1 are real."""

    b: int
    h: int
    w: int
    cin: int
    cout: int

    @property
    def hp(self):
        return self.h + 2

    @property
    def wp(self):
        return self.w + 2

    @property
    def rows(self):
        return self.b * self.hp * self.wp

    @property
    def big(self):  # dx's shift of the 2x2 window: (q-1)*wp + q-1, the front rows of a gradient
        return self.wp + 1

    def cell(self, r):
        """Row r (int32 array, r >= 0) as (image, grid row, grid column) of the hp x wp grid."""
        rem = lax.rem(r, self.hp * self.wp)
        return lax.div(r, self.hp * self.wp), lax.div(rem, self.wp), lax.rem(rem, self.wp)

    def real(self, r):
        """Whether block row r (int32 array, r >= 0) is one of the h+1 x w+1 real blocks."""
        _, m, n = self.cell(r)
        return (m < self.h + 1) & (n < self.w + 1)

    def real_grad_row(self, q):
        """Whether row q of a block-form gradient (front rows first) holds data."""
        return (q >= self.big) & self.real(jnp.maximum(q - self.big, 0))


def _store(o_ref, rows, cols, val, ok):
    """o_ref[rows, cols] = val where ok: a scatter (Triton stores element by element at the given
    addresses). The masked lanes' rows are sent past o_ref's end, where Pallas' interpreter (which
    writes every lane, the old value where masked) drops them instead of racing a real store."""
    from jax.experimental.pallas import triton as plgpu

    rows = jnp.where(ok, rows, o_ref.shape[0])
    plgpu.store(o_ref.at[rows, cols], val.astype(o_ref.dtype), mask=ok)


def _tile_index(r0, c0, tile):
    """The epilogue's output tile as its rows [bm, 1] and columns [1, bn]."""
    bm, bn = tile
    return (r0 + lax.broadcasted_iota(jnp.int32, (bm, 1), 0), c0 + lax.broadcasted_iota(jnp.int32, (1, bn), 1))


def _relu_masked(mask_ref, acc, r0, c0, tile, live):
    """acc where the ReLU output at the same rows and columns (``mask_ref``, masked to ``live``
    rows) is > 0, else 0: the ReLU's derivative, 0 at 0 as jax.nn.relu's."""
    from jax.experimental import pallas as pl

    mask = implicit_gemm._load(mask_ref.at[pl.ds(r0, tile[0]), pl.ds(c0, tile[1])], jnp.broadcast_to(live, tile))
    return jnp.where(mask > 0, acc, 0.0)


@dataclasses.dataclass(frozen=True)
class ToNextInput:
    """Forward epilogue of layer ``g``: its blocks as the next layer's padded input (ReLU, zero
    ring), or with ``last`` as the output image (the ring cropped)."""

    g: Grid
    last: bool
    operands: Tuple = ()

    @property
    def out_shape(self):
        h2, w2, c = 2 * self.g.h, 2 * self.g.w, self.g.cout
        return (self.g.b * h2 * w2, c) if self.last else (self.g.b * (h2 + 2) * (w2 + 2), c)

    def store(self, o_ref, extra, acc, r0, c0, tile):
        g, (bm, bn), c = self.g, tile, self.g.cout
        r, col = _tile_index(r0, c0, tile)
        bb, m, n = g.cell(r)
        ry, rx, o = lax.div(col, 2 * c), lax.rem(lax.div(col, c), 2), lax.rem(col, c)
        y, x = 2 * m + ry, 2 * n + rx  # [bm, bn]: the pixel of the full output, = of the padded next input
        h2, w2 = 2 * g.h, 2 * g.w
        ok = (r < g.rows) & (m < g.h + 1) & (n < g.w + 1)
        inside = (y >= 1) & (y <= h2) & (x >= 1) & (x <= w2)
        if self.last:
            _store(o_ref, (bb * h2 + y - 1) * w2 + x - 1, jnp.broadcast_to(o, (bm, bn)), acc, ok & inside)
        else:
            val = jnp.where(inside, jnp.maximum(acc, 0.0), 0.0)
            _store(
                o_ref,
                (bb * (h2 + 2) + y) * (w2 + 2) + x,
                jnp.broadcast_to(o, (bm, bn)),
                val,
                jnp.broadcast_to(ok, (bm, bn)),
            )


@dataclasses.dataclass(frozen=True)
class ToPrevBlocks:
    """Backward epilogue of layer ``g``'s dx: times the ReLU's mask (``operands[0]``, layer g's
    input, > 0), stored as the previous layer ``prev``'s block-form gradient (after its front rows).
    Every element of that gradient's real rows is stored once, so the column sums of what a program
    stores, summed over programs, are prev's bias gradient (``col_sums``): no pass over it for them."""

    g: Grid
    prev: Grid
    operands: Tuple = ()
    col_sums = True

    @property
    def out_shape(self):
        return (self.prev.big + self.prev.rows, 4 * self.prev.cout)

    def store(self, o_ref, extra, acc, r0, c0, tile):
        g, p, c = self.g, self.prev, self.g.cin
        r, col = _tile_index(r0, c0, tile)
        live = r < g.rows
        val = _relu_masked(extra[0], acc, r0, c0, tile, live)
        bb, y, x = g.cell(r)  # pixel of the padded input = of prev's full output
        dst = p.big + (bb * p.hp + lax.div(y, 2)) * p.wp + lax.div(x, 2)
        phase = lax.rem(y, 2) * 2 + lax.rem(x, 2)
        _store(o_ref, jnp.broadcast_to(dst, tile), phase * c + col, val, jnp.broadcast_to(live, tile))
        # rows past g.rows hold acc of masked-zero input, but their val is not stored: zero them here
        return jnp.sum(jnp.where(live, val, 0.0), axis=0)


@dataclasses.dataclass(frozen=True)
class ToInputImage:
    """Backward epilogue of the first layer's dx where the chain applied the ReLU to its input
    itself (``deconv_chain(..., relu_input=True)``): times the mask (``operands[0]``, the padded
    input, > 0), the ring cropped, stored as the gradient of the pre-activation image."""

    g: Grid
    operands: Tuple = ()

    @property
    def out_shape(self):
        return (self.g.b * self.g.h * self.g.w, self.g.cin)

    def store(self, o_ref, extra, acc, r0, c0, tile):
        g = self.g
        r, col = _tile_index(r0, c0, tile)
        live = r < g.rows
        bb, y, x = g.cell(r)
        ok = live & (y >= 1) & (y <= g.h) & (x >= 1) & (x <= g.w)
        dst = (bb * g.h + y - 1) * g.w + x - 1
        _store(
            o_ref,
            jnp.broadcast_to(dst, tile),
            jnp.broadcast_to(col, tile),
            _relu_masked(extra[0], acc, r0, c0, tile, live),
            jnp.broadcast_to(ok, tile),
        )


def _tile(g: Grid):
    return implicit_gemm.layer_tile((g.h, g.w), g.cin, g.cout, (K, K), (S, S), True)


def _pad_flat(x):
    """[b, h, w, c] -> its one-pixel zero pad, flattened to rows [b*(h+2)*(w+2), c]."""
    return jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0))).reshape(-1, x.shape[-1])


def _grids(dims, ws):
    b, h, w = dims
    out = []
    for wk in ws:
        out.append(Grid(b, h, w, wk.shape[2], wk.shape[3] // (S * S)))
        h, w = 2 * h, 2 * w
    return tuple(out)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5))
def _chain(x, ws, bs, dims, interpret, relu_input):
    return _chain_fwd(x, ws, bs, dims, interpret, relu_input)[0]


def _chain_fwd(x, ws, bs, dims, interpret, relu_input):
    grids = _grids(dims, ws)
    xs, a = [], _pad_flat(jax.nn.relu(x) if relu_input else x)
    for i, (g, wk, b) in enumerate(zip(grids, ws, bs)):
        xs.append(a)
        epi = ToNextInput(g, last=i == len(grids) - 1)
        a = implicit_gemm._forward_call(a, wk, g.wp, g.rows, interpret, jnp.tile(b, S * S), _tile(g), epilogue=epi)
    g = grids[-1]
    return a.reshape(g.b, 2 * g.h, 2 * g.w, g.cout), (tuple(xs), ws, bs)


def _chain_bwd(dims, interpret, relu_input, res, dy):
    xs, ws, bs = res
    grids = _grids(dims, ws)
    g = grids[-1]
    # the last layer's block-form gradient from the image: its ring of zeros, the 2x2 phases into
    # the columns, the junk blocks' row and column, dx's front rows (one XLA fusion)
    d = jnp.pad(dy, ((0, 0), (1, 1), (1, 1), (0, 0))).reshape(g.b, g.h + 1, S, g.w + 1, S, g.cout)
    d = d.transpose(0, 1, 3, 2, 4, 5).reshape(g.b, g.h + 1, g.w + 1, S * S * g.cout)
    d = jnp.pad(d, ((0, 0), (0, 1), (0, 1), (0, 0))).reshape(g.rows, S * S * g.cout)
    gb = jnp.pad(d, ((g.big, 0), (0, 0)))
    dws, dbs, dx = [None] * len(ws), [None] * len(ws), None
    # the last layer's bias gradient from the image itself (the blocks' sum is the pixels' sum)
    dbs[-1] = jnp.sum(dy, axis=(0, 1, 2), dtype=jnp.float32).astype(bs[-1].dtype)
    for i in reversed(range(len(ws))):
        g, wk, x = grids[i], ws[i], xs[i]
        dws[i] = implicit_gemm._dw(x, gb, S, S, g.wp, g.rows, interpret, g_off=g.big, g_ok=g.real).astype(wk.dtype)
        wt = jnp.swapaxes(wk[::-1, ::-1], 2, 3)  # dx: the forward kernel on gb, the window reversed
        if i > 0:
            epi = ToPrevBlocks(g, grids[i - 1], operands=(x,))
        else:
            epi = ToInputImage(g, operands=(x,)) if relu_input else None
        out = implicit_gemm._forward_call(
            gb, wt, g.wp, g.rows, interpret, tile=_tile(g), row_ok=g.real_grad_row, epilogue=epi
        )
        if i > 0:
            gb, part = out
            dbs[i - 1] = part.sum(0).astype(bs[i - 1].dtype)  # the programs' sums of what they stored
        elif relu_input:
            dx = out.reshape(g.b, g.h, g.w, g.cin)
        else:
            dx = out.reshape(g.b, g.hp, g.wp, g.cin)[:, 1:-1, 1:-1]
    return dx.astype(xs[0].dtype), tuple(dws), tuple(dbs)


_chain.defvjp(_chain_fwd, _chain_bwd)


def deconv_chain(
    x: jax.Array,
    kernels: Sequence[jax.Array],
    biases: Sequence[jax.Array],
    impl: str = "auto",
    relu_input: bool = False,
) -> jax.Array:
    """relu(...relu(x ⋆ w_0 + b_0)...) ⋆ w_n + b_n: the 4x4 / stride-2 'SAME' deconvolutions of
    ``kernels`` (block-order operands, ``conv.blocks_order``: [2, 2, cin, 4*cout]) with ReLU
    between them and none after the last, on x [b, h, w, cin] -> [b, h*2^n, w*2^n, cout_last].
    ``impl``: as ``implicit_gemm.shift_matmul`` ('xla': ``conv.conv_transpose2d_implicit`` a layer
    at a time, the reference). The last layer's cout is padded to ``out_width`` inside.
    ``relu_input``: x is a pre-activation and the chain starts with relu(x); backward, the first
    dx kernel then applies its mask and crops in its epilogue (``ToInputImage``), so XLA neither
    re-derives the mask from x's producer nor crops dx."""
    if impl not in implicit_gemm.IMPLS:
        raise ValueError(f"deconv_chain: impl must be one of {', '.join(implicit_gemm.IMPLS)}, got {impl!r}")
    impl = (implicit_gemm.AUTO_IMPL or impl) if impl == "auto" else impl
    kernels, biases = list(kernels), list(biases)
    widths = [x.shape[-1]] + [k.shape[-1] // (S * S) for k in kernels]
    for i, (k, b) in enumerate(zip(kernels, biases)):
        if k.ndim != 4 or k.shape[:2] != (2, 2) or k.shape[2] != widths[i] or b.shape != (widths[i + 1],):
            raise ValueError(
                f"deconv_chain: layer {i} kernel {k.shape} / bias {b.shape} do not follow "
                f"channels {widths} (kernel [2, 2, cin, 4*cout], bias [cout])"
            )
    if not fits(widths, (K, K), (S, S), "SAME"):
        raise ValueError(
            f"deconv_chain: channels {widths} do not fit the kernels (all but the last "
            f"a power of two >= {implicit_gemm.MIN_WIDTH})"
        )

    def xla(x, kernels, biases):
        x = jax.nn.relu(x) if relu_input else x
        for i, (k, b) in enumerate(zip(kernels, biases)):
            x = conv.conv_transpose2d_implicit(x, k, (S, S), "SAME", impl="xla", layout="gemm", bias=b)
            x = jax.nn.relu(x) if i < len(kernels) - 1 else x
        return x

    def pallas(x, kernels, biases, interpret):
        cout, cp = widths[-1], out_width(widths[-1])
        k, b = kernels[-1], biases[-1]
        if cp != cout:  # zero output channels so the last blocks are s*s*cp wide; cropped below
            k = jnp.pad(k.reshape(2, 2, k.shape[2], S * S, cout), ((0, 0),) * 4 + ((0, cp - cout),))
            k, b = k.reshape(2, 2, -1, S * S * cp), jnp.pad(b, (0, cp - cout))
        y = _chain(x, tuple(kernels[:-1]) + (k,), tuple(biases[:-1]) + (b,), tuple(x.shape[:3]), interpret, relu_input)
        return y[..., :cout] if cp != cout else y

    if impl == "auto":
        n = len(kernels)
        return lax.platform_dependent(
            x,
            *kernels,
            *biases,
            default=lambda x, *a: xla(x, a[:n], a[n:]),
            cuda=lambda x, *a: pallas(x, list(a[:n]), list(a[n:]), False),
        )
    if impl == "xla":
        return xla(x, kernels, biases)
    return pallas(x, kernels, biases, impl == "interpret")
