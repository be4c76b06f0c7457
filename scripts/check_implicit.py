"""The Pallas implicit-GEMM layers (network.conv_impl=implicit) against the GEMM layers they replace,
at the paper network's shapes with K vmapped seeds, on the GPU: agreement and time of each layer.

  python scripts/check_implicit.py [--seeds 16] [--batch 64] [--reps 5] [--out FILE.json]

For every encoder conv and every decoder deconv from 8x8 up (the layers conv_impl=implicit changes),
the bf16 layer's output (with a bias, added in the kernels as the trainer's layers do) and the
gradients of its input, kernel and bias of a weighted sum of it in the
Pallas form and in the matmul form (``conv.conv2d`` / ``conv_transpose2d``, conv_impl=matmul):
each form's largest difference from the exact values (the same bf16 inputs in float32 at full
precision) relative to the largest exact value, and the median time of one forward + backward (10
per timed call; the implicit form's best over --blocks tiles). Exits 1 where the implicit form's
difference exceeds --tol (the matmul form's are reported beside it, not checked). The update's own rate
is ``python -m sfjax.bench train --variants bfloat16-matmul,bfloat16-implicit``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp

from sfjax.kernels import conv, implicit_gemm

LAYERS = implicit_gemm.PAPER_LAYERS
CHECKED = ("out", "dx", "dw", "db")  # the implicit form's, against the exact values; --tol applies


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=16)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--tol", type=float, default=2e-2, help="largest relative difference allowed (bf16)")
    p.add_argument("--impl", default="auto", help="implicit_gemm impl: auto (Pallas on a GPU), interpret, xla")
    p.add_argument(
        "--blocks",
        default=f"{implicit_gemm.BLOCK_M}x{implicit_gemm.BLOCK_N}",
        help="comma list of BLOCK_MxBLOCK_N tiles to time the kernels with (the first is checked "
        "for agreement too), e.g. 64x128,128x128,128x64",
    )
    p.add_argument(
        "--layers",
        default=",".join(l[0] for l in LAYERS),
        help="comma list of the layers to check (default: all of them)",
    )
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    names, wanted = [l[0] for l in LAYERS], args.layers.split(",")
    unknown = [n for n in wanted if n not in names]
    if unknown:
        p.error(f"--layers: unknown layer(s) {', '.join(unknown)}; valid: {', '.join(names)}")
    chosen = [l for l in LAYERS if l[0] in wanted]
    tiles = [tuple(int(v) for v in t.split("x")) for t in args.blocks.split(",")]
    # each layer at every tile of --blocks (LAYER_TILES would override them); the module's state
    # is put back after, for a caller in the same process (the tests)
    saved = implicit_gemm.LAYER_TILES, implicit_gemm.BLOCK_M, implicit_gemm.BLOCK_N
    implicit_gemm.LAYER_TILES = {}
    try:
        return _check(args, tiles, chosen, argv)
    finally:
        implicit_gemm.LAYER_TILES, implicit_gemm.BLOCK_M, implicit_gemm.BLOCK_N = saved


def _check(args, tiles, chosen, argv):
    rows, bad = [], []
    for name, size, cin, cout, k, s, pad, transposed in chosen:
        kx, kw, kg, kb = jax.random.split(jax.random.PRNGKey(0), 4)
        x = jax.random.normal(kx, (args.seeds, args.batch, size, size, cin), jnp.bfloat16)
        w = (jax.random.normal(kw, (args.seeds, k, k, cin, cout)) / (k * (cin**0.5))).astype(jnp.bfloat16)
        b = (0.1 * jax.random.normal(kb, (args.seeds, cout))).astype(jnp.bfloat16)
        ref_op = conv.conv_transpose2d if transposed else conv.conv2d
        new_op = conv.conv_transpose2d_implicit if transposed else conv.conv2d_implicit
        # with a bias, as the trainer's layers: added after the matmul form, in the implicit kernels
        ref_fn = lambda x, w, b: ref_op(x, w, (s, s), pad) + b
        new_fn = lambda x, w, b, **kw_: new_op(x, w, (s, s), pad, bias=b, **kw_)
        out_shape = jax.eval_shape(lambda x, w: ref_op(x, w, (s, s), pad), x[0], w[0]).shape
        g = jax.random.normal(kg, (args.seeds,) + out_shape, jnp.float32)

        def make(fn, **kw_):
            loss = lambda x, w, b, g: jnp.sum(fn(x, w, b, **kw_).astype(jnp.float32) * g)
            one = jax.vmap(jax.value_and_grad(loss, argnums=(0, 1, 2)))

            def many(x, w, b, g):  # 10 forward + backward passes per call, chained so none is dropped
                def body(i, c):
                    v, (dx, dw, db) = one(x + c[0], w, b, g)
                    return (c[0] + 1e-3 * dx, c[1] + v.sum() + db.sum(), dw)

                return jax.lax.fori_loop(0, 10, body, (jnp.zeros_like(x), 0.0, jnp.zeros_like(w)))

            return jax.jit(one), jax.jit(many)

        @jax.jit
        def exact(x, w, b, g):  # ref_fn in float32: its output and the gradients of sum(out * g)
            def one(x, w, b, g):
                out, vjp = jax.vjp(ref_fn, x, w, b)
                return out, vjp(g)

            f32 = lambda v: v.astype(jnp.float32)
            with jax.default_matmul_precision("highest"):
                return jax.vmap(one)(f32(x), f32(w), f32(b), f32(g.astype(jnp.bfloat16)))

        def timed(fn, **kw_):
            one, many = make(fn, **kw_)
            out = jax.jit(jax.vmap(lambda x, w, b: fn(x, w, b, **kw_)))(x, w, b)
            val = (out, jax.block_until_ready(one(x, w, b, g))[1])
            jax.block_until_ready(many(x, w, b, g))
            times = []
            for _ in range(args.reps):
                t = time.perf_counter()
                jax.block_until_ready(many(x, w, b, g))
                times.append((time.perf_counter() - t) / 10)
            return val, sorted(times)[len(times) // 2]

        (va, (dxa, dwa, dba)), ta = timed(ref_fn)
        by_tile = {}
        for bm, bn in tiles:  # the module's tile sizes are read when a kernel is traced
            implicit_gemm.BLOCK_M, implicit_gemm.BLOCK_N = bm, bn
            res = timed(new_fn, impl=args.impl)
            by_tile[f"{bm}x{bn}"] = res[1] * 1e3
            if (bm, bn) == tiles[0]:
                (vb, (dxb, dwb, dbb)), tb = res
        tb = min(by_tile.values()) / 1e3
        rel = lambda a, b: float(
            jnp.max(jnp.abs(a.astype(jnp.float32) - b.astype(jnp.float32)))
            / (jnp.max(jnp.abs(a.astype(jnp.float32))) + 1e-30)
        )
        # Both forms against the exact values: the same bf16 inputs in float32 at full precision
        # (no TF32, no bf16 rounding of a GEMM's output or of split-K partial sums). On the H100 on
        # 2026-12-21 the two forms' dw differed by 3.7% (up_2) and 2.8% (up_3) while dw's kernel
        # accumulates in float32: a difference says nothing of which form is off, the exact one does
        # (on the H200 the same day: the implicit one, by a miscompile of dw's kernel taking the bias's
        # sums, scripts/diag_dw.py; implicit_gemm.DW_COL_SUMS).
        # The cotangent is bf16(g), as each bf16 layer's backward pass sees it.
        ve, (dxe, dwe, dbe) = exact(x, w, b, g)
        err = dict(
            out=rel(ve, vb),
            dx=rel(dxe, dxb),
            dw=rel(dwe, dwb),
            db=rel(dbe, dbb),
            out_matmul=rel(ve, va),
            dx_matmul=rel(dxe, dxa),
            dw_matmul=rel(dwe, dwa),
            db_matmul=rel(dbe, dba),
            dw_forms=rel(dwa, dwb),
        )
        row = dict(
            layer=name,
            input=[size, size, cin],
            cout=cout,
            kernel=k,
            stride=s,
            seeds=args.seeds,
            batch=args.batch,
            matmul_ms=ta * 1e3,
            implicit_ms=tb * 1e3,
            matmul_over_implicit=ta / tb,
            implicit_ms_by_tile=by_tile,
            rel_err=err,
        )
        rows.append(row)
        if max(err[key] for key in CHECKED) > args.tol:
            bad.append(name)
        print(
            f"{name:7s} {size:3d}x{size:<3d}x{cin:<4d}-> {cout:4d}  matmul {ta * 1e3:7.3f} ms  implicit "
            f"{tb * 1e3:7.3f} ms  ({ta / tb:4.2f}x)  rel err to exact: implicit / matmul  "
            + "  ".join(f"{key} {err[key]:.1e} / {err[key + '_matmul']:.1e}" for key in CHECKED)
            + "  tiles "
            + " ".join(f"{t} {v:.3f}" for t, v in by_tile.items()),
            flush=True,
        )
    total = lambda key: sum(r[key] for r in rows)
    print(
        f"all     matmul {total('matmul_ms'):.3f} ms  implicit {total('implicit_ms'):.3f} ms  "
        f"({total('matmul_ms') / total('implicit_ms'):.2f}x)  device {jax.devices()[0].device_kind}"
    )
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump(
                dict(
                    command="python scripts/check_implicit.py " + " ".join(argv or sys.argv[1:]),
                    device=jax.devices()[0].device_kind,
                    jax=jax.__version__,
                    layers=rows,
                ),
                f,
                indent=1,
            )
    if bad:
        print(f"check_implicit: {', '.join(bad)} differ by more than --tol {args.tol}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
