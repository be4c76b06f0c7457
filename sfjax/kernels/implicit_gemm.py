"""Implicit-GEMM convolution: a sum of row-shifted matrix products, as Pallas (Triton) kernels.

Why. ``conv.conv_transpose2d`` writes every input pixel's k x k output taps to memory and
overlap-adds them; ``conv2d`` writes the k x k patch of every output pixel. On an H100 the 16-seed
update spent 2.24 of its 8.07 ms moving the decoder's tap tensors and 0.86 ms on the first conv's
patches (docs/RESULTS.md, the profile). Every layer of the paper network is, on its input
flattened row-major with row stride S (one row per pixel), the same primitive

    out[r] = sum_{jy < qy, jx < qx}  x[r + jy*S + jx] @ w[jy, jx]              (``shift_matmul``)

a stride-1 qy x qx correlation (a strided conv after space-to-depth, a transposed conv in block
form: ``conv``); the outputs whose window wraps past a row's end are junk the caller crops.
Here each output tile loads its qy*qx shifted input tiles straight from x, so no patch or tap
tensor ever exists. The VJP is two kernels of the same kind:

    dx = the same sum over dout (front-padded), with w flipped in (jy, jx) and transposed
    dw[jy, jx] = x[off : off + rows]^T @ dout,  off = jy*S + jx   (split over rows, then summed)

With a bias (``shift_matmul(..., bias=)``, what the layers pass) the forward kernel adds it to
its accumulator; the bias's gradient, dout's column sums, is XLA's reduction in the VJP
(``DW_COL_SUMS``: dw's kernel summing the dout tiles it loads miscompiled on the GPU, and was
slower).

``impl='auto'`` takes the kernels where the program is lowered for CUDA (``lax.platform_dependent``,
so a jax.export for CUDA from a CPU host gets them too) and elsewhere the XLA form: the same sum
as qy*qx GEMMs of row slices. For the kernels, channel counts that do not suit Triton's tiles
(powers of two, at least 16) are zero-padded; rows are not: a tile that runs past an operand's end
loads it masked (zeros there), so x, dout and the residual x of dw are read where they lie instead
of copied into longer buffers first (0.67 GB a 16-seed update, scripts/aot_gpu.py of commit df03f4a); only dx's front
pad of dout is still a copy, and dw reads dout inside it, so that dout is written once, not once
plain and once padded (0.70 GB more). ``impl='interpret'`` runs the kernels in Pallas'
interpreter on any backend, which is how tests/test_implicit_gemm.py checks them on the CPU; it
also lowers them to Triton there.
"""

from __future__ import annotations

import functools
from typing import Optional, Tuple

import jax
import jax.numpy as jnp
from jax import lax

IMPLS = ("auto", "pallas", "interpret", "xla")
# What impl='auto' calls (``shift_matmul``, ``implicit_chain.deconv_chain``) take, read when they
# are traced. None: by the platform lowered for (the Pallas kernels on a GPU, XLA's reference form
# elsewhere). "interpret" runs the kernels' own arithmetic through a whole network on the CPU
# (scripts/grad_error.py of commit df03f4a, scripts/update_error.py of commit df03f4a, tests); any other of IMPLS likewise everywhere.
AUTO_IMPL = None
BLOCK_M = 64  # output rows per program (forward, dx)
BLOCK_N = 128  # output columns per program
BLOCK_K = 64  # reduction chunk: input channels (forward, dx) or rows (dw)
DW_ROWS_PER_SPLIT = 2048  # dw: each program reduces about this many rows; the splits are summed
DW_MIN_PROGRAMS = 32  # dw: split the rows further until a call (one seed) has this many programs
DW_MAX_SPLITS = 64
MIN_WIDTH = 16  # Triton's smallest dot operand: narrower channel counts are zero-padded
NUM_WARPS, NUM_STAGES = 4, 3  # Triton launch: 128 threads a program, loads pipelined 3 deep
# The bias's gradient is XLA's column sum of dout, not dw's kernel's: with the sums taken from the
# same pipelined dout tile as the dot, Triton's code on an H200 (jax 0.11.2) gave dw off by up to
# 4-7% of its largest value at up_2 / up_3 (64% at BLOCK_N = 256), while no sums, 1 stage,
# BLOCK_N = 64 or BLOCK_K = 32 each gave float32 rounding (scripts/diag_dw.py of commit df03f4a,
# its logs at that commit): a miscompile, not rounding. Without the sums the
# kernel also ran 0.53 / 0.39 ms at up_2 / up_3 (16 seeds) against 0.90 / 0.81 with them unpipelined.
DW_COL_SUMS = False
DW_NUM_STAGES = NUM_STAGES
# dw's own reduction chunk (its rows, and its cin block), column block and warps; 0: BLOCK_K /
# BLOCK_N / NUM_WARPS. Set
# apart because the best launch for dw is not the forward's and dx's: on an H100 (2026-12-22,
# its log at commit df03f4a) dw alone ran fastest at BLOCK_K = 128, NUM_WARPS = 8
# (up_2 0.414 -> 0.396 ms, up_3 0.406 -> 0.359, 16 seeds), while the same constants for every
# kernel slowed the whole update from 2,911 to 2,679 updates/s (knobs/). Untimed in the update.
DW_BLOCK_K = 0
DW_BLOCK_N = 0
DW_NUM_WARPS = 0
# dw with all of a window's shifts in one program (``_dw_shifts_call``) where it has at most this
# many (0: never): each dout tile is loaded once for the qy*qx shifts' products instead of once
# per shift (4x fewer dout reads at the decoder's 2x2 block windows), at qy*qx float32
# accumulators a program (so not the 3x3 encoder window's 9). Off until timed on a GPU
# (scripts/diag_dw.py of commit df03f4a, its "shifts" variants); the same sums in the interpreter (tests).
DW_SHIFTS_TOGETHER = 0

# The tile of a paper layer's forward and dx kernels where it is not (BLOCK_M, BLOCK_N): the best
# of `python scripts/check_implicit.py of commit df03f4a --blocks 64x128,128x128` on an H100 (2026-12-21,
# docs/results/gpu_2026-12-21/check.log): up_2's forward + backward ran 1.154 ms at 128x128
# against 1.457 at 64x128 (16 seeds x 64 frames), conv_0's 0.241 against 0.248; the other four
# were fastest at 64x128. Any tile gives the same sums (to float32 rounding: a dot's width may
# change its order); a layer of another shape gets the default. Clear it to time every layer
# at one tile.
LAYER_TILES = {"conv_0": (128, 128), "up_2": (128, 128)}

# The layers of Fig. 3 (64x64x4 frames) that network.conv_impl=implicit computes here:
# (name, input size, cin, cout, kernel, stride, padding, transposed). The decoder's 2x2 and 4x4
# layers keep the tap form (sfjax.agent.layers.ImplicitConvTranspose).
PAPER_LAYERS = (
    ("conv_0", 64, 4, 32, 8, 4, "VALID", False),
    ("conv_1", 15, 32, 64, 4, 2, "VALID", False),
    ("conv_2", 6, 64, 64, 3, 1, "VALID", False),
    ("up_2", 8, 256, 128, 4, 2, "SAME", True),
    ("up_3", 16, 128, 64, 4, 2, "SAME", True),
    ("up_4", 32, 64, 4, 4, 2, "SAME", True),
)


def layer_tile(
    size: Tuple[int, int], cin: int, cout: int, kernel: Tuple[int, int], strides: Tuple[int, int], transposed: bool
) -> Optional[Tuple[int, int]]:
    """``LAYER_TILES``' tile of the paper layer of this shape (input size (h, w), channels, kernel
    size (kh, kw), strides, a deconvolution or not), else None (the default tile)."""
    key = (tuple(size), cin, cout, tuple(kernel), tuple(strides), transposed)
    for name, n, ci, co, k, s, _, tr in PAPER_LAYERS:
        if key == ((n, n), ci, co, (k, k), (s, s), tr):
            return LAYER_TILES.get(name)
    return None


def offsets(qy: int, qx: int, stride: int) -> Tuple[int, ...]:
    """The row shifts jy*stride + jx of a qy x qx window, in w's (jy, jx) order."""
    return tuple(jy * stride + jx for jy in range(qy) for jx in range(qx))


def rows_needed(w_shape, stride: int, rows: int) -> int:
    """How many rows x must have for ``rows`` outputs: rows + the largest shift."""
    qy, qx = w_shape[:2]
    return rows + (qy - 1) * stride + qx - 1


def shift_matmul(
    x: jax.Array,
    w: jax.Array,
    stride: int,
    rows: int,
    impl: str = "auto",
    bias=None,
    tile: Optional[Tuple[int, int]] = None,
) -> jax.Array:
    """out[r] = sum_{jy, jx} x[r + jy*stride + jx] @ w[jy, jx] (+ bias) for r < rows.

    x: [L, cin] with L >= ``rows_needed``; w: [qy, qx, cin, n]; bias: [n] or None. Returns [rows, n]
    in x's dtype, accumulated in float32. Unbatched: ``jax.vmap`` over seeds adds a grid axis to
    the kernels. The forward kernel adds the bias to its accumulator (added after the call, XLA
    would write and re-read the layer's output for it); its gradient, the column sums of the output
    gradient, is reduced by XLA in the VJP (``DW_COL_SUMS``). Rows the caller crops must get a zero
    gradient (they do: a crop's transpose pads with zeros), since every row's gradient enters the
    bias's. ``tile`` (block_m,
    block_n): the forward and dx kernels' output tile (default (BLOCK_M, BLOCK_N)); the values
    depend on it only by float32 rounding.
    """
    if impl not in IMPLS:
        raise ValueError(f"shift_matmul: impl must be one of {', '.join(IMPLS)}, got {impl!r}")
    impl = (AUTO_IMPL or impl) if impl == "auto" else impl
    qy, qx, cin, n = w.shape
    if x.ndim != 2 or x.shape[1] != cin:
        raise ValueError(f"shift_matmul: x {x.shape} does not match w {w.shape} (x: [rows, {cin}])")
    if x.shape[0] < rows_needed(w.shape, stride, rows):
        raise ValueError(
            f"shift_matmul: x has {x.shape[0]} rows, {rows} outputs with shifts up to "
            f"{(qy - 1) * stride + qx - 1} need {rows_needed(w.shape, stride, rows)}"
        )
    if tile is not None and not (len(tile) == 2 and all(t >= MIN_WIDTH and t & (t - 1) == 0 for t in tile)):
        raise ValueError(f"shift_matmul: tile must be two powers of two >= {MIN_WIDTH}, got {tile!r}")
    tile = None if tile is None else tuple(int(t) for t in tile)
    if bias is not None and bias.shape != (n,):
        raise ValueError(f"shift_matmul: bias {bias.shape} does not match w {w.shape} (bias: [{n}])")
    if impl == "auto":  # chosen when lowering, by the platform lowered for (jax.export included)
        return lax.platform_dependent(
            x,
            w,
            bias,
            default=lambda x, w, b: _shift_matmul_xla(x, w, stride, rows, b),
            cuda=lambda x, w, b: _kernels(x, w, stride, rows, False, b, tile),
        )
    if impl == "xla":
        return _shift_matmul_xla(x, w, stride, rows, bias)
    return _kernels(x, w, stride, rows, impl == "interpret", bias, tile)


def _kernels(x, w, stride, rows, interpret, bias=None, tile=None):
    """The Pallas kernels. Triton wants power-of-two tiles of at least 16: channel counts are
    zero-padded to that and the padding cropped from the output."""
    cin, n = w.shape[2:]
    cp, np_ = _padded_width(cin), _padded_width(n)
    if cp != cin:
        x = jnp.pad(x, ((0, 0), (0, cp - cin)))
    if cp != cin or np_ != n:
        w = jnp.pad(w, ((0, 0), (0, 0), (0, cp - cin), (0, np_ - n)))
    if bias is not None and np_ != n:
        bias = jnp.pad(bias, (0, np_ - n))
    out = _shift_matmul_pallas(x, w, bias, stride, rows, interpret, tile)
    return out[:, :n] if np_ != n else out


def _padded_width(c: int) -> int:
    return max(MIN_WIDTH, 1 << (c - 1).bit_length())


def _shift_matmul_xla(x, w, stride, rows, bias=None):
    """The reference: qy*qx GEMMs of row slices (XLA copies each slice)."""
    qy, qx = w.shape[:2]
    acc = None
    for j, off in enumerate(offsets(qy, qx, stride)):
        part = jnp.dot(x[off : off + rows], w[j // qx, j % qx], preferred_element_type=jnp.float32)
        acc = part if acc is None else acc + part
    if bias is not None:
        acc = acc + bias.astype(jnp.float32)
    return acc.astype(x.dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5, 6))
def _shift_matmul_pallas(x, w, b, stride, rows, interpret, tile):
    return _forward_call(x, w, stride, rows, interpret, b, tile)


def _fwd(x, w, b, stride, rows, interpret, tile):
    return _forward_call(x, w, stride, rows, interpret, b, tile), (x, w, b)


def _bwd(stride, rows, interpret, tile, res, g):
    x, w, b = res
    qy, qx = w.shape[:2]
    big = (qy - 1) * stride + qx - 1
    # dx[t] = sum_j g[t - off_j] @ w_j^T = sum_j gpad[t + (big - off_j)] @ w_j^T: the reversed
    # window has shift big - off_j, so it is the forward kernel on gpad with w flipped, transposed.
    # (The front pad stays a copy: a masked load at a negative row is fine for Triton, but Pallas'
    # interpreter, which the CPU tests run, reads NaN there.)
    gpad = jnp.pad(g, ((big, 0), (0, 0)))  # rows past its end: the forward kernel's masked loads
    wt = jnp.swapaxes(w[::-1, ::-1], 2, 3)
    dx = _forward_call(gpad, wt, stride, x.shape[0], interpret, tile=tile)
    # dw reads g inside gpad (from row big) rather than g itself: g is usually a fusion's output
    # (the caller's crop and depth-to-space, transposed), and with both kernels on one buffer XLA
    # writes it once instead of once plain and once padded.
    sums = b is not None and DW_COL_SUMS
    dw = _dw(x, gpad, qy, qx, stride, rows, interpret, g_off=big, col_sums=sums)
    if b is None:
        return dx.astype(x.dtype), dw.astype(w.dtype), None
    # db from gpad (its front rows are zeros): the buffer the kernels read anyway, so XLA reduces a
    # bf16 array instead of recomputing g's producer (12.12 GB a 16-seed update against 12.46 from
    # g, scripts/aot_gpu.py of commit df03f4a)
    dw, db = dw if sums else (dw, jnp.sum(gpad, axis=0, dtype=jnp.float32))
    return dx.astype(x.dtype), dw.astype(w.dtype), db.astype(b.dtype)


_shift_matmul_pallas.defvjp(_fwd, _bwd)


def _cdiv(a: int, b: int) -> int:
    return -(-a // b)


def _load(ref, mask):
    """A masked load of a block view (``ref.at[...]``): zeros where ``mask`` is false, so a tile
    may run past the array's end without the array being padded first. Triton never dereferences
    the masked lanes; Pallas' interpreter reads past the end as padding, which the mask zeroes."""
    from jax.experimental.pallas import triton as plgpu

    return plgpu.load(ref, mask=mask, other=0)


def _compiler_params(interpret, num_stages=None, num_warps=None):
    if interpret:
        return {}
    from jax.experimental.pallas import triton as plgpu

    stages = NUM_STAGES if num_stages is None else num_stages
    return dict(compiler_params=plgpu.CompilerParams(num_warps=num_warps or NUM_WARPS, num_stages=stages))


def _dw_block_k() -> int:
    """dw's reduction chunk (``DW_BLOCK_K``, else ``BLOCK_K``)."""
    return DW_BLOCK_K or BLOCK_K


def _forward_call(x, w, stride, rows, interpret, bias=None, tile=None, row_ok=None, epilogue=None):
    """The forward kernel: one program per (BLOCK_M rows, BLOCK_N columns) of the output, its
    reduction a loop over (shift, channel chunk) that Triton can software-pipeline; ``bias`` [n]
    added to the float32 accumulator.

    For ``implicit_chain`` (the decoder's layers writing each other's layouts): ``row_ok(q)``, q an
    int32 [bm, 1] of x's rows, masks x's rows that hold no data (an input whose junk rows were never
    written), and ``epilogue`` stores the accumulator itself (``epilogue.store``: anywhere in an
    output of ``epilogue.out_shape``, with ``epilogue.operands`` as extra inputs) instead of as the
    [rows, n] output. With ``epilogue.col_sums`` its ``store`` also returns a float32 [bn] sum of
    what it stored, each program's written to a second output [programs along the rows, n], so
    the call returns (out, sums)."""
    from jax.experimental import pallas as pl

    qy, qx, cin, n = w.shape
    bm, bn = tile or (BLOCK_M, BLOCK_N)
    bn, bk = min(n, bn), min(cin, BLOCK_K)
    chunks = cin // bk
    rows_p = _cdiv(rows, bm) * bm
    length = x.shape[0]
    w = w.reshape(qy * qx, cin, n)

    extra = () if epilogue is None else tuple(epilogue.operands)

    def kernel(x_ref, w_ref, *refs):
        o_ref = refs[-1]
        r0 = pl.program_id(0) * bm
        if row_ok is None:
            r = r0 + lax.broadcasted_iota(jnp.int32, (bm, bk), 0)
        else:
            r = r0 + lax.broadcasted_iota(jnp.int32, (bm, 1), 0)  # the predicate on a column, broadcast

        def body(t, acc):
            j, c0 = lax.div(t, chunks), lax.rem(t, chunks) * bk
            off = lax.div(j, qx) * stride + lax.rem(j, qx)
            # the last tile's rows past x's end are junk outputs (cropped): masked, not padded, so x
            # is read where it lies instead of copied into a longer buffer first
            ok = r + off < length
            if row_ok is not None:
                ok = jnp.broadcast_to(ok & row_ok(r + off), (bm, bk))
            a = _load(x_ref.at[pl.ds(r0 + off, bm), pl.ds(c0, bk)], ok)
            b = w_ref[j, pl.ds(c0, bk), :]
            return acc + jnp.dot(a, b, preferred_element_type=jnp.float32)

        acc = lax.fori_loop(0, qy * qx * chunks, body, jnp.zeros((bm, bn), jnp.float32))
        if bias is not None:
            acc = acc + refs[0][...].astype(jnp.float32)[None, :]
        if epilogue is None:
            o_ref[...] = acc.astype(o_ref.dtype)
        else:
            first = 0 if bias is None else 1
            o_ref = refs[-2] if sums else o_ref
            part = epilogue.store(o_ref, refs[first : first + len(extra)], acc, r0, pl.program_id(1) * bn, (bm, bn))
            if sums:
                refs[-1][...] = part

    in_specs = [pl.BlockSpec(x.shape, lambda i, k: (0, 0)), pl.BlockSpec((qy * qx, cin, bn), lambda i, k: (0, 0, k))]
    operands = (x, w)
    if bias is not None:
        in_specs.append(pl.BlockSpec((bn,), lambda i, k: (k,)))
        operands += (bias,)
    for a in extra:  # whole arrays: the epilogue indexes them itself
        in_specs.append(pl.BlockSpec(a.shape, lambda i, k, nd=a.ndim: (0,) * nd))
        operands += (a,)
    sums = epilogue is not None and getattr(epilogue, "col_sums", False)
    if epilogue is None:
        out_shape, out_spec = (rows_p, n), pl.BlockSpec((bm, bn), lambda i, k: (i, k))
    else:
        out_shape = tuple(epilogue.out_shape)
        out_spec = pl.BlockSpec(out_shape, lambda i, k: (0,) * len(out_shape))
    out_struct = jax.ShapeDtypeStruct(out_shape, x.dtype)
    if sums:
        out_struct = (out_struct, jax.ShapeDtypeStruct((rows_p // bm, n), jnp.float32))
        out_spec = (out_spec, pl.BlockSpec((None, bn), lambda i, k: (i, k)))
    out = pl.pallas_call(
        kernel,
        out_shape=out_struct,
        grid=(rows_p // bm, n // bn),
        in_specs=in_specs,
        out_specs=out_spec,
        interpret=interpret,
        name="shift_matmul",
        **_compiler_params(interpret),
    )(*operands)
    return out[:rows] if epilogue is None else out


def dw_splits(rows: int, tiles: int) -> int:
    """How many row splits dw's reduction of ``rows`` rows gets, for ``tiles`` (shift, cin block,
    n block) output tiles: about DW_ROWS_PER_SPLIT rows each, and at least DW_MIN_PROGRAMS programs
    in all. Why the floor: the encoder's small layers have only 8 or 9 tiles a seed, so one split
    is 128-144 programs for 16 seeds, one 128-thread program per SM of an H100, each reducing all
    2,304-3,136 rows alone (scripts/aot_gpu.py of commit df03f4a lists the launches). Never below dw's BLOCK_K rows
    a split (``DW_BLOCK_K``)."""
    splits = max(rows // DW_ROWS_PER_SPLIT, _cdiv(DW_MIN_PROGRAMS, tiles))
    return max(1, min(DW_MAX_SPLITS, splits, rows // _dw_block_k()))


def _dw(x, g, qy, qx, stride, rows, interpret, g_off=0, col_sums=False, g_ok=None):
    """dw by the kernel the launch constants choose: all of a window's shifts in one program
    (``DW_SHIFTS_TOGETHER``, no column sums) or one program per shift (``_dw_call``). ``g_ok(r)``,
    r an int32 [bk, 1] of output rows: which of g's rows hold data (``implicit_chain``: a g whose
    junk rows were never written); x's rows past its end are then masked too, since such an x has
    no ``rows_needed`` tail."""
    if qy * qx <= DW_SHIFTS_TOGETHER and not col_sums:
        return _dw_shifts_call(x, g, qy, qx, stride, rows, interpret, g_off=g_off, g_ok=g_ok)
    return _dw_call(x, g, qy, qx, stride, rows, interpret, g_off=g_off, col_sums=col_sums, g_ok=g_ok)


def _dw_call(x, g, qy, qx, stride, rows, interpret, g_off=0, col_sums=False, g_ok=None):
    """dw[jy, jx] = x[off : off + rows]^T @ g[g_off : g_off + rows], float32: one program per
    (shift, cin block, n block, split of the rows); the splits keep enough programs in flight and
    are summed here. ``col_sums``: also g's column sums over those rows (a bias's gradient), each
    program summing the g tiles it loads; returns (dw, sums). Off in the VJP (``DW_COL_SUMS``): kept
    as the miscompile's reproduction for scripts/diag_dw.py of commit df03f4a, and tested in the interpreter."""
    from jax.experimental import pallas as pl

    cin, n, (bc, bn, bk) = x.shape[1], g.shape[1], _dw_tiles(x, g, rows, g_off)
    splits = dw_splits(rows, qy * qx * (cin // bc) * (n // bn))
    chunk = _cdiv(_cdiv(rows, splits), bk) * bk

    def kernel(x_ref, g_ref, o_ref, *sum_ref):
        j = pl.program_id(0)
        off = lax.div(j, qx) * stride + lax.rem(j, qx)
        c0, n0, s0 = pl.program_id(1) * bc, pl.program_id(2) * bn, pl.program_id(3) * chunk

        def body(t, carry):
            acc, cs = carry
            r = s0 + t * bk
            (a,), b = _dw_tile_loads(x_ref, g_ref, r, (off,), g_off, c0, n0, (bc, bn, bk), rows, g_ok)
            if col_sums:
                cs = cs + jnp.sum(b.astype(jnp.float32), axis=0)
            return acc + jnp.dot(a.T, b, preferred_element_type=jnp.float32), cs

        acc, cs = lax.fori_loop(0, chunk // bk, body, (jnp.zeros((bc, bn), jnp.float32), jnp.zeros((bn,), jnp.float32)))
        o_ref[...] = acc
        if col_sums:
            sum_ref[0][...] = cs

    out_shape = [jax.ShapeDtypeStruct((splits, qy * qx, cin, n), jnp.float32)]
    out_specs = [pl.BlockSpec((None, None, bc, bn), lambda j, c, k, s: (s, j, c, k))]
    if col_sums:  # every program's sums; those of shift 0 and cin block 0 are the ones kept
        out_shape.append(jax.ShapeDtypeStruct((splits, qy * qx, cin // bc, n), jnp.float32))
        out_specs.append(pl.BlockSpec((None, None, None, bn), lambda j, c, k, s: (s, j, c, k)))
    outs = pl.pallas_call(
        kernel,
        out_shape=tuple(out_shape),
        grid=(qy * qx, cin // bc, n // bn, splits),
        in_specs=[pl.BlockSpec(x.shape, lambda j, c, k, s: (0, 0)), pl.BlockSpec(g.shape, lambda j, c, k, s: (0, 0))],
        out_specs=tuple(out_specs),
        interpret=interpret,
        name="shift_matmul_dw",
        **_compiler_params(interpret, DW_NUM_STAGES, DW_NUM_WARPS),
    )(x, g)
    dw = outs[0].sum(0).reshape(qy, qx, cin, n)
    return (dw, outs[1][:, 0, 0].sum(0)) if col_sums else dw


def _dw_tiles(x, g, rows, g_off):
    """dw's (cin block, n block, row chunk), after checking g holds the rows read."""
    if g.shape[0] < g_off + rows:
        raise ValueError(f"dw: g has {g.shape[0]} rows, {rows} from row {g_off} need {g_off + rows}")
    bk = _dw_block_k()
    return min(x.shape[1], bk), min(g.shape[1], DW_BLOCK_N or BLOCK_N), bk


def _dw_tile_loads(x_ref, g_ref, r, offs, g_off, c0, n0, tiles, rows, g_ok=None):
    """One row chunk of dw's products: the x tile at rows r + off for each shift of ``offs``, and
    the g tile at rows r + g_off, loaded once. Rows past the last output (the last split's tail)
    are masked to zero on both sides: zero rows add nothing, and x[r + off] exists for every
    r < rows (rows_needed). With ``g_ok`` (``_dw``), g's rows without data are masked as well, and
    x's past its end (zeros x NaN garbage would still be NaN)."""
    from jax.experimental import pallas as pl

    bc, bn, bk = tiles
    rr = r + lax.broadcasted_iota(jnp.int32, (bk, 1), 0)
    live = rr < rows
    if g_ok is None:
        x_live = [live] * len(offs)
    else:
        x_live = [live & (rr + off < x_ref.shape[0]) for off in offs]
        live = live & g_ok(rr)
    xs = [
        _load(x_ref.at[pl.ds(r + off, bk), pl.ds(c0, bc)], jnp.broadcast_to(ok, (bk, bc)))
        for off, ok in zip(offs, x_live)
    ]
    return xs, _load(g_ref.at[pl.ds(r + g_off, bk), pl.ds(n0, bn)], jnp.broadcast_to(live, (bk, bn)))


def _dw_shifts_call(x, g, qy, qx, stride, rows, interpret, g_off=0, g_ok=None):
    """``_dw_call``'s dw (no column sums) with one program per (cin block, n block, split): each g
    tile it loads enters the qy*qx shifts' products, one float32 accumulator each
    (``DW_SHIFTS_TOGETHER``)."""
    from jax.experimental import pallas as pl

    cin, n, (bc, bn, bk) = x.shape[1], g.shape[1], _dw_tiles(x, g, rows, g_off)
    shifts = offsets(qy, qx, stride)
    splits = dw_splits(rows, (cin // bc) * (n // bn))
    chunk = _cdiv(_cdiv(rows, splits), bk) * bk

    def kernel(x_ref, g_ref, o_ref):
        c0, n0, s0 = pl.program_id(0) * bc, pl.program_id(1) * bn, pl.program_id(2) * chunk

        def body(t, accs):
            xs, b = _dw_tile_loads(x_ref, g_ref, s0 + t * bk, shifts, g_off, c0, n0, (bc, bn, bk), rows, g_ok)
            return tuple(acc + jnp.dot(a.T, b, preferred_element_type=jnp.float32) for acc, a in zip(accs, xs))

        accs = lax.fori_loop(0, chunk // bk, body, tuple(jnp.zeros((bc, bn), jnp.float32) for _ in shifts))
        for j, acc in enumerate(accs):
            o_ref[j] = acc

    out = pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct((splits, qy * qx, cin, n), jnp.float32),
        grid=(cin // bc, n // bn, splits),
        in_specs=[pl.BlockSpec(x.shape, lambda c, k, s: (0, 0)), pl.BlockSpec(g.shape, lambda c, k, s: (0, 0))],
        out_specs=pl.BlockSpec((None, qy * qx, bc, bn), lambda c, k, s: (s, 0, c, k)),
        interpret=interpret,
        name="shift_matmul_dw",
        **_compiler_params(interpret, DW_NUM_STAGES, DW_NUM_WARPS),
    )(x, g)
    return out.sum(0).reshape(qy, qx, cin, n)
