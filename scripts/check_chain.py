"""The decoder's chain of kernels (network.conv_impl=chain, sfjax/kernels/implicit_chain.py) against the
same layers one kernel call at a time (conv_impl=implicit), at the paper decoder's shapes
(8x8x256 -> 64x64x4) with K vmapped seeds, on the GPU: agreement and time.

  python scripts/check_chain.py [--seeds 16] [--batch 64] [--reps 5] [--tol 2e-2] [--out FILE.json]

For the chain and for the per-layer form (both bf16, ``impl`` as given: auto takes the Pallas
kernels on a GPU): the output and the gradients of the input, the three kernels and the three
biases of a weighted sum of it, each form's largest difference from the exact values (the same
bf16 inputs in float32 through the XLA form) relative to the largest exact value, and the median
time of one forward + backward (10 per timed call). Both forms round their activations to bf16 at
the same points, so the chain is checked against the per-layer form, not the exact values (bf16
activations alone put both about 1e-1 from those at one frame): exits 1 where the chain's largest
difference from the per-layer form's, relative as above, exceeds --tol. The update's own rate is ``python -m sfjax.bench train --variants bfloat16-chain-gemm``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp

from sfjax.kernels import conv, implicit_chain, implicit_gemm

WIDTHS = (256, 128, 64, 4)  # up_2's input, then up_2 / up_3 / up_4's outputs (Fig. 3)
SIZE = 8


def forward_backward(fn):
    """fn's output and its VJP of g, for one seed: (out, dx, dws, dbs)."""

    def one(x, ks, bs, g):
        y, vjp = jax.vjp(fn, x, ks, bs)
        return (y,) + vjp(g.astype(y.dtype))

    return one


def per_layer(x, ks, bs, impl):
    """conv_impl=implicit's decoder from up_1's ReLU on: one shift_matmul (and its VJP) a layer."""
    x = jax.nn.relu(x)  # the decoder's ReLU after up_1 (the chain takes it: relu_input)
    for i, (k, b) in enumerate(zip(ks, bs)):
        x = conv.conv_transpose2d_implicit(x, k, (2, 2), "SAME", impl=impl, layout="gemm", bias=b)
        x = jax.nn.relu(x) if i < len(ks) - 1 else x
    return x


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=16)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--tol", type=float, default=2e-2, help="largest relative difference allowed (bf16)")
    p.add_argument("--impl", default="auto", choices=implicit_gemm.IMPLS)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    K, B = args.seeds, args.batch
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    x = jax.random.normal(keys[0], (K, B, SIZE, SIZE, WIDTHS[0])).astype(jnp.bfloat16)  # up_1's pre-activation
    ks = tuple(
        (jax.random.normal(keys[1 + i], (K, 2, 2, WIDTHS[i], 4 * WIDTHS[i + 1])) * (4 * WIDTHS[i]) ** -0.5).astype(
            jnp.bfloat16
        )
        for i in range(3)
    )
    bs = tuple((0.1 * jax.random.normal(keys[4 + i], (K, WIDTHS[i + 1]))).astype(jnp.bfloat16) for i in range(3))
    out_size = SIZE * 8
    g = jax.random.normal(keys[7], (K, B, out_size, out_size, WIDTHS[-1])).astype(jnp.bfloat16)

    forms = {
        "chain": lambda x, k, b: implicit_chain.deconv_chain(x, k, b, args.impl, relu_input=True),
        "per_layer": lambda x, k, b: per_layer(x, k, b, args.impl),
    }
    f32 = lambda t: jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), t)
    exact = jax.tree_util.tree_leaves(
        jax.jit(jax.vmap(forward_backward(lambda x, k, b: per_layer(x, k, b, "xla"))))(*f32((x, ks, bs, g)))
    )
    names = ["out", "dx"] + [f"dw_{i}" for i in range(3)] + [f"db_{i}" for i in range(3)]
    report = dict(
        device=jax.devices()[0].device_kind,
        seeds=K,
        batch=B,
        impl=args.impl,
        command="python scripts/check_chain.py " + " ".join(argv or sys.argv[1:]),
    )
    rel = lambda got, ref: {
        n: float(
            jnp.abs(a.astype(jnp.float32) - e.astype(jnp.float32)).max()
            / jnp.maximum(jnp.abs(e.astype(jnp.float32)).max(), 1e-30)
        )
        for n, a, e in zip(names, got, ref)
    }
    outs = {
        form: jax.tree_util.tree_leaves(jax.jit(jax.vmap(forward_backward(fn)))(x, ks, bs, g))
        for form, fn in forms.items()
    }
    vs_layers = rel(outs["chain"], outs["per_layer"])
    for form, fn in forms.items():
        diffs = rel(outs[form], exact)

        def many(x, ks, bs, g):  # 10 forward + backward passes a call, chained so none is dropped
            def body(i, c):
                out = jax.vmap(forward_backward(fn))(c, ks, bs, g)
                return c + 0 * out[1].astype(c.dtype)  # dx

            return jax.lax.fori_loop(0, 10, body, x)

        timed = jax.jit(many)
        jax.block_until_ready(timed(x, ks, bs, g))
        times = []
        for _ in range(args.reps):
            t = time.perf_counter()
            jax.block_until_ready(timed(x, ks, bs, g))
            times.append((time.perf_counter() - t) / 10)
        ms = sorted(times)[len(times) // 2] * 1e3
        worst = max(diffs.values())
        report[form] = dict(ms=round(ms, 4), rel_diff_exact=diffs, worst_exact=worst)
        print(
            f"{form:9s} {ms:8.3f} ms fwd+bwd  from exact: worst {worst:.2e}  "
            + "  ".join(f"{n} {d:.1e}" for n, d in diffs.items()),
            flush=True,
        )
    worst = max(vs_layers.values())
    failed = not worst <= args.tol
    report["chain"].update(rel_diff_per_layer=vs_layers, worst_per_layer=worst)
    print(
        f"chain from per-layer: worst {worst:.2e}  "
        + "  ".join(f"{n} {d:.1e}" for n, d in vs_layers.items())
        + ("  FAILED" if failed else "  ok"),
        flush=True,
    )
    report["chain_over_per_layer"] = round(report["per_layer"]["ms"] / report["chain"]["ms"], 3)
    print(f"chain / per-layer speed: {report['chain_over_per_layer']:.3f}x")
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=1)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
