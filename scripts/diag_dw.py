"""Where the implicit-GEMM dw kernel is off on the GPU: ``implicit_gemm._dw`` alone at a
decoder layer's block-form shapes, against the exact product in float32, under launch variants.

  python scripts/diag_dw.py [--layers up_2,up_3] [--seeds 16] [--batch 64] [--out FILE.json]
                            [--reps 20 --best-out FILE]

With ``--reps`` and ``--best-out``, FILE gets the ``--kernel NAME=INT`` arguments of
``python -m sfjax.bench train`` for the fastest launch (over all --layers' summed time) that is
exact to --tol on every layer and beats "default" by --margin, or nothing where none does: a
device command can time that launch in the whole update without a person reading the log.

Why. On an H200 (2026-12-21, docs/results/gpu_2026-12-21_h200/check.log) the implicit form's dw
of up_2 and up_3 was 4.1% and 2.8% (of the largest value) from the exact values while the matmul
form's was 0.3%, and every other layer's (and every layer's on the CPU, in Pallas' interpreter)
was at bf16 rounding. up_2 and up_3 are the only layers whose dw has more than one block of
output columns (n = 512 and 256 at BLOCK_N = 128). Each variant changes one launch choice
(pipeline depth, warps, row splits, tile widths, the bias sums, vmap), and the error is broken down
by shift j and column block, so one run on the device says which choice the error follows. It
followed the bias's column sums taken in the kernel (pipelined 2 or 3 deep); the VJP now leaves
them to XLA (``implicit_gemm.DW_COL_SUMS``). Exits 1 where a variant that the VJP can run
("default", "stages1") is off by more than --tol; the "sums" and "tune" variants are reported, not
checked (a "tune" launch that is off is a finding, not a failure of what the VJP runs).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from sfjax.kernels import implicit_gemm as ig

# name -> (module attributes set while the variant is traced, col_sums, vmapped). "default" is
# what the VJP runs (no sums, the loads pipelined NUM_STAGES deep); "sums*" take the bias's
# gradient in the kernel (DW_COL_SUMS), the form that miscompiled: on the H200 on 2026-12-21 every
# "sums" variant below was off by 2-64% except sums_stages1, sums_bn64, sums_bk32, sums_one_seed.
VARIANTS = {
    "default": ({}, False, True),
    "stages1": ({"DW_NUM_STAGES": 1}, False, True),
    "sums": ({}, True, True),
    "sums_stages1": ({"DW_NUM_STAGES": 1}, True, True),
    "sums_stages2": ({"DW_NUM_STAGES": 2}, True, True),
    "sums_warps8": ({"NUM_WARPS": 8}, True, True),
    "sums_split1": ({"DW_MIN_PROGRAMS": 1, "DW_ROWS_PER_SPLIT": 1 << 30}, True, True),
    "sums_bn64": ({"BLOCK_N": 64}, True, True),
    "sums_bn256": ({"BLOCK_N": 256}, True, True),
    "sums_bk32": ({"BLOCK_K": 32}, True, True),
    "sums_one_seed": ({}, True, False),
    "sums_bn64_stages1": ({"BLOCK_N": 64, "DW_NUM_STAGES": 1}, True, True),
    # launches of the committed kernel to time against "default" (dw is about a third of the
    # implicit layers' time): wider tiles and more warps suit Hopper's wgmma. dw's own constants
    # (DW_*), so that --best-out's launch leaves the forward and dx kernels as they are (the same
    # launch for every kernel slowed the update: docs/results/gpu_2026-12-22/knobs/); until
    # 2026-12-22 these set BLOCK_N / BLOCK_K / NUM_WARPS, the same dw kernels
    "tune_bn256": ({"DW_BLOCK_N": 256}, False, True),
    "tune_bk128": ({"DW_BLOCK_K": 128}, False, True),
    "tune_warps8": ({"DW_NUM_WARPS": 8}, False, True),
    "tune_bn256_warps8": ({"DW_BLOCK_N": 256, "DW_NUM_WARPS": 8}, False, True),
    "tune_bk128_warps8": ({"DW_BLOCK_K": 128, "DW_NUM_WARPS": 8}, False, True),
    "tune_stages4": ({"DW_NUM_STAGES": 4}, False, True),
    # all four shifts in one program (implicit_gemm.DW_SHIFTS_TOGETHER): g read once, not 4 times
    "shifts": ({"DW_SHIFTS_TOGETHER": 4}, False, True),
    "shifts_bn64": ({"DW_SHIFTS_TOGETHER": 4, "BLOCK_N": 64}, False, True),
    "shifts_warps8": ({"DW_SHIFTS_TOGETHER": 4, "NUM_WARPS": 8}, False, True),
    "shifts_bn64_warps8": ({"DW_SHIFTS_TOGETHER": 4, "BLOCK_N": 64, "NUM_WARPS": 8}, False, True),
}
CHECKED = ("default", "stages1")  # the launches the VJP runs, as committed or with DW_NUM_STAGES = 1


def block_shapes(size: int, batch: int, qy: int = 2, qx: int = 2):
    """conv_transpose2d_implicit's shift_matmul operands for a size x size input (k = 2q, s = 2)."""
    hp = wp = size + 2 * (qy - 1)
    rows = batch * hp * wp
    big = (qy - 1) * wp + qx - 1
    return dict(stride=wp, rows=rows, x_rows=rows + big, g_rows=rows + big, g_off=big, qy=qy, qx=qx)


def exact_dw(x, g, s):
    """dw[j] = x[off_j : off_j + rows]^T @ g[g_off : g_off + rows] in float32, full precision."""
    xf, gf = x.astype(jnp.float32), g[s["g_off"] : s["g_off"] + s["rows"]].astype(jnp.float32)
    outs = [
        jnp.einsum("rc,rn->cn", xf[o : o + s["rows"]], gf, precision="highest")
        for o in ig.offsets(s["qy"], s["qx"], s["stride"])
    ]
    return jnp.stack(outs).reshape(s["qy"], s["qx"], x.shape[1], g.shape[1]), gf.sum(0)


def run_variant(name, x, g, s, interpret, reps=0):
    """The variant's (dw, column sums or None) and, with ``reps``, the median ms of one call."""
    attrs, col_sums, vmapped = VARIANTS[name]
    saved = {k: getattr(ig, k) for k in attrs}
    for k, v in attrs.items():
        setattr(ig, k, v)
    try:
        fn = lambda x, g: ig._dw(
            x, g, s["qy"], s["qx"], s["stride"], s["rows"], interpret, g_off=s["g_off"], col_sums=col_sums
        )  # the kernel _bwd would pick
        call, args = (jax.jit(jax.vmap(fn)), (x, g)) if vmapped else (jax.jit(fn), (x[0], g[0]))
        out = jax.block_until_ready(call(*args))  # traced here, with the variant's attributes
        if not vmapped:
            out = jax.tree.map(lambda v: v[None], out)
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            jax.block_until_ready(call(*args))
            times.append((time.perf_counter() - t) * 1e3)
        ms = sorted(times)[len(times) // 2] if times else None
        return (out if col_sums else (out, None)), ms
    finally:
        for k, v in saved.items():
            setattr(ig, k, v)


def breakdown(dw, ref, n_block):
    """The relative error overall, by shift j, by column block, and the share of entries off by
    more than 1% of the largest value."""
    d = np.abs(np.asarray(dw, np.float64) - np.asarray(ref, np.float64))
    scale = float(np.abs(np.asarray(ref)).max()) + 1e-30
    qy, qx, _, n = ref.shape[1:]
    d = d.reshape(d.shape[0], qy * qx, -1, n)
    return dict(
        rel=float(d.max() / scale),
        by_shift=[float(d[:, j].max() / scale) for j in range(qy * qx)],
        by_col_block=[float(d[..., c : c + n_block].max() / scale) for c in range(0, n, n_block)],
        by_seed=[float(d[i].max() / scale) for i in range(d.shape[0])],
        share_over_1pct=float((d > 0.01 * scale).mean()),
    )


def best_launch(rows, tol: float, margin: float) -> dict:
    """The attributes of the fastest exact variant without in-kernel sums, summed over layers,
    if it is faster than "default" by the fraction ``margin``; else {} (keep the committed one)."""
    total, exact, seen = {}, {}, {}
    for r in rows:
        v = r["variant"]
        if VARIANTS[v][1] or not VARIANTS[v][2] or r.get("ms") is None:
            continue  # the sums form (not what the VJP runs), the one-seed call, failed or untimed rows
        total[v] = total.get(v, 0.0) + r["ms"]
        exact[v] = exact.get(v, True) and r["rel"] <= tol
        seen[v] = seen.get(v, 0) + 1
    layers = len({r["layer"] for r in rows})
    ok = [v for v in total if exact[v] and seen[v] == layers]  # timed and exact on every layer
    if "default" not in ok:
        return {}
    best = min(ok, key=total.get)
    return dict(VARIANTS[best][0]) if total[best] < (1 - margin) * total["default"] else {}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--layers", default="up_2,up_3")
    p.add_argument("--seeds", type=int, default=16)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--interpret", action="store_true", help="Pallas' interpreter (any backend: the CPU test)")
    p.add_argument(
        "--tol",
        type=float,
        default=1e-3,
        help="largest relative error of the checked"
        " variants (both sides see the same bf16 inputs: float32 rounding only)",
    )
    p.add_argument("--reps", type=int, default=0, help="time each variant: the median ms of this many calls")
    p.add_argument("--out", default=None)
    p.add_argument(
        "--best-out",
        default=None,
        help="write the fastest exact launch's --kernel"
        " arguments here (empty: keep the committed launch); needs --reps",
    )
    p.add_argument(
        "--margin",
        type=float,
        default=0.03,
        help="--best-out: how much faster than default a launch must be (fraction of the summed time)",
    )
    args = p.parse_args(argv)
    if args.best_out and not args.reps:
        p.error("--best-out needs --reps (the launches' times)")
    layers = {l[0]: l for l in ig.PAPER_LAYERS if l[7]}
    for name in args.layers.split(","):
        if name not in layers:
            p.error(f"--layers: {name!r} is not a decoder layer; valid: {', '.join(layers)}")
    for v in args.variants.split(","):
        if v not in VARIANTS:
            p.error(f"--variants: unknown {v!r}; valid: {', '.join(VARIANTS)}")
    rows, bad = [], []
    for name in args.layers.split(","):
        _, size, cin, cout, k, stride, _, _ = layers[name]
        s = block_shapes(size, args.batch)
        n = cout * stride * stride
        kx, kg = jax.random.split(jax.random.PRNGKey(1))
        x = jax.random.normal(kx, (args.seeds, s["x_rows"], cin), jnp.bfloat16)
        g = jax.random.normal(kg, (args.seeds, s["g_rows"], n), jnp.bfloat16)
        ref, ref_sums = jax.jit(jax.vmap(lambda x, g: exact_dw(x, g, s)))(x, g)
        for v in args.variants.split(","):
            try:
                (dw, sums), ms = run_variant(v, x, g, s, args.interpret, args.reps)
            except Exception as e:  # a variant Triton refuses is reported, the others still run
                print(f"{name} {v:12s} failed: {type(e).__name__}: {str(e)[:200]}", flush=True)
                rows.append(dict(layer=name, variant=v, error=f"{type(e).__name__}: {str(e)[:500]}"))
                continue
            seeds = dw.shape[0]
            r = dict(
                ms=ms,
                **breakdown(
                    dw,
                    ref[:seeds],
                    min(n, VARIANTS[v][0].get("DW_BLOCK_N") or VARIANTS[v][0].get("BLOCK_N", ig.BLOCK_N)),
                ),
            )
            if sums is not None:
                r["db_rel"] = float(jnp.max(jnp.abs(sums - ref_sums[:seeds])) / (jnp.max(jnp.abs(ref_sums)) + 1e-30))
            if v in CHECKED and r["rel"] > args.tol:
                bad.append(f"{name} {v}")
            rows.append(dict(layer=name, variant=v, cin=cin, n=n, **{k_: s[k_] for k_ in ("rows", "stride")}, **r))
            print(
                f"{name} {v:12s} dw rel {r['rel']:.1e}  >1%: {r['share_over_1pct']:.1e}  by shift "
                + " ".join(f"{e:.1e}" for e in r["by_shift"])
                + "  by col block "
                + " ".join(f"{e:.1e}" for e in r["by_col_block"])
                + (f"  db {r['db_rel']:.1e}" if "db_rel" in r else "")
                + f"  worst seed {int(np.argmax(r['by_seed']))} {max(r['by_seed']):.1e}"
                + (f"  {ms:.3f} ms" if ms is not None else ""),
                flush=True,
            )
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump(
                dict(
                    command="python scripts/diag_dw.py " + " ".join(argv or sys.argv[1:]),
                    device=jax.devices()[0].device_kind,
                    jax=jax.__version__,
                    rows=rows,
                ),
                f,
                indent=1,
            )
    if args.best_out:
        best = best_launch(rows, args.tol, args.margin)
        line = " ".join(f"--kernel {k}={v}" for k, v in best.items())
        print(f"diag_dw: best launch: {line or 'default (the committed one)'}", flush=True)
        with open(args.best_out, "w", encoding="utf-8") as f:
            f.write(line + "\n" if line else "")
    if bad:
        print(f"diag_dw: {', '.join(bad)} off by more than --tol {args.tol}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
