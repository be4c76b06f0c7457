"""How far each conv_impl's bf16 gradients lie from float32, per parameter of the paper's SF network.

  python scripts/grad_error.py [--forms xla,matmul,implicit,chain] [--batch 8] [--seeds 1]
                               [--impl auto|interpret] [--out FILE.json]

For every form: the gradient of a fixed random linear function of all of ``SFNetwork``'s outputs
(φ, the reconstruction, the reward, ψ, Bφ, Q) with respect to every parameter, with the network in
bf16 (``network.dtype``'s default), against the same gradient in float32 through XLA. The
reference has the form's own parameter layout (``kernel_layout='gemm'`` for implicit and chain),
and every form starts from the same initial values (each layout draws the same hwio kernels).
Printed and written per leaf: ||g - g_ref|| / ||g_ref|| (``forms``), and the error's part along
g_ref, <g - g_ref, g_ref> / ||g_ref||^2 (``along``: about 0 for rounding to nearest, a bias's
sign and size otherwise; with K seeds their mean); and the first for every output (φ, the
reconstruction, ψ, Q, ...) of the forward pass, which is also what acting and the tests compute
(``--batch 80``: the acting batch of the published runs, whose rows fill no whole tile, unlike 64).
``--seeds K``: K seeds' networks (other initial values, inputs and cotangents) vmapped, as the
trainer runs them, each seed against its own float32 reference computed without vmap; the worst
seed's error is written. The one check of the kernels' batching over seeds against XLA on a GPU
with the whole network (``scripts/check_chain.py`` checks the decoder's).

``--impl auto`` runs the Pallas kernels on a GPU (XLA's reference form elsewhere); ``interpret``
runs them in Pallas' interpreter on any backend, so on the CPU this shows the kernels' own
rounding. A GPU run that shows larger errors than the interpreter's on the same inputs would
point to the GPU's kernels: that was the open question after the chain learned worse on Map3
(docs/RESULTS.md, "The chain in learning").
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp

from sfjax.agent import networks as nets
from sfjax.kernels import implicit_gemm

FORMS = {"xla": "hwio", "matmul": "hwio", "implicit": "gemm", "chain": "gemm"}


def grads(form: str, dtype, impl: str, obs, cot, key):
    """(d<cot, outputs>/d params, outputs) of one form, its kernels in ``impl`` (see the module doc).
    ``key`` one PRNG key, or K keys with obs and cot for K seeds (a leading axis): then vmapped, the
    trainer's form, each seed its own parameters."""
    net = nets.SFNetwork(dtype=dtype, conv_impl=form, kernel_layout=FORMS[form], num_tasks=2)

    def loss(p, o, c):
        out = {k: v.astype(jnp.float32) for k, v in net.apply(p, o).items()}
        return sum(jnp.vdot(c[k], v) for k, v in out.items()), out

    many = key.ndim == 2
    params = (jax.vmap(net.init) if many else net.init)(key, obs)
    g = jax.grad(loss, has_aux=True)
    saved, implicit_gemm.AUTO_IMPL = implicit_gemm.AUTO_IMPL, None if impl == "auto" else impl
    try:
        return jax.jit(jax.vmap(g) if many else g)(params, obs, cot)
    finally:
        implicit_gemm.AUTO_IMPL = saved


def _per_leaf(f, tree, ref) -> dict:
    """{leaf path: f(a, b)} over two trees of one structure (b the reference, a cast to float32)."""
    return {
        jax.tree_util.keystr(path): float(f(a.astype(jnp.float32), b))
        for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(tree)[0], jax.tree_util.tree_leaves(ref))
    }


def along(tree, ref) -> dict:
    """{leaf path: <a - b, b> / <b, b>}: the part of the error along the reference itself. Rounding
    to nearest leaves it about 0 (its errors are as often with as against b); a consistent bias,
    e.g. rounding toward zero or a lost term, shows here though it hides in the norm of a - b."""
    return _per_leaf(lambda a, b: jnp.vdot(a - b, b) / jnp.maximum(jnp.vdot(b, b), 1e-30), tree, ref)


def rel_errors(tree, ref) -> dict:
    """{leaf path: ||a - b|| / ||b||} of two trees of one structure (b the reference)."""
    return _per_leaf(lambda a, b: jnp.linalg.norm(a - b) / jnp.maximum(jnp.linalg.norm(b), 1e-30), tree, ref)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--forms", default="xla,matmul,implicit,chain")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument(
        "--seeds",
        type=int,
        default=1,
        help="K > 1: K seeds' networks vmapped, as the trainer runs "
        "them, each seed against its own unvmapped float32 reference (the worst seed's error)",
    )
    p.add_argument("--impl", default="auto", choices=("auto", "interpret"))
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.seeds < 1 or args.batch < 1:
        print(f"grad_error: --seeds and --batch must be at least 1, got {args.seeds} and {args.batch}", file=sys.stderr)
        return 2
    forms = args.forms.split(",")
    bad = [f for f in forms if f not in FORMS]
    if bad:
        print(f"grad_error: unknown form(s) {', '.join(bad)}; valid: {', '.join(FORMS)}", file=sys.stderr)
        return 2
    k_obs, k_init, k_cot = jax.random.split(jax.random.PRNGKey(0), 3)
    k = args.seeds
    obs = jax.random.uniform(k_obs, (args.batch, 64, 64, 4) if k == 1 else (k, args.batch, 64, 64, 4))
    keys = k_init if k == 1 else jax.random.split(k_init, k)
    shapes = jax.eval_shape(nets.SFNetwork(num_tasks=2).init_with_output, k_init, obs[0] if k > 1 else obs)[0]
    leaves, tree = jax.tree_util.tree_flatten(shapes)
    lead = () if k == 1 else (k,)
    cot = jax.tree_util.tree_unflatten(
        tree, [jax.random.normal(kk, lead + s.shape) for kk, s in zip(jax.random.split(k_cot, len(leaves)), leaves)]
    )
    seed = lambda t, i: jax.tree_util.tree_map(lambda a: a[i], t)
    worst = lambda errs: {n: max(e[n] for e in errs) for n in errs[0]}  # the worst seed's
    mean = lambda errs: {n: sum(e[n] for e in errs) / len(errs) for n in errs[0]}  # a bias adds up over seeds
    report = dict(
        device=jax.devices()[0].device_kind,
        batch=args.batch,
        seeds=k,
        impl=args.impl,
        command="python scripts/grad_error.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        forms={},
        outputs={},
        along={},
    )
    refs = {}
    for form in forms:
        layout = FORMS[form]
        if layout not in refs:  # float32 through XLA, in this layout; full precision (a GPU's default is TF32);
            with jax.default_matmul_precision("highest"):  # with K seeds one unvmapped call a seed
                ref_form = "xla" if layout == "hwio" else "implicit"
                refs[layout] = (
                    [grads(ref_form, jnp.float32, "xla", obs, cot, k_init)]
                    if k == 1
                    else [grads(ref_form, jnp.float32, "xla", obs[i], seed(cot, i), keys[i]) for i in range(k)]
                )
        g, out = grads(form, jnp.bfloat16, args.impl, obs, cot, keys)
        mine = [(g, out)] if k == 1 else [(seed(g, i), seed(out, i)) for i in range(k)]
        report["forms"][form] = worst([rel_errors(a, r[0]) for (a, _), r in zip(mine, refs[layout])])
        report["outputs"][form] = worst([rel_errors(o, r[1]) for (_, o), r in zip(mine, refs[layout])])
        report["along"][form] = mean([along(a, r[0]) for (a, _), r in zip(mine, refs[layout])])
        print(f"grad_error: {form} done", flush=True)
        if args.out:  # after every form, so that a run cut short keeps the forms it finished
            with open(args.out, "w") as f:
                json.dump(report, f, indent=1)
    for what, title in (
        ("outputs", "output"),
        ("forms", "parameter gradient"),
        ("along", "<g - g_ref, g_ref> / |g_ref|^2"),
    ):
        print(f"{title:50s} " + " ".join(f"{f:>9s}" for f in forms))
        for n in report[what][forms[0]]:
            print(f"{n:50s} " + " ".join(f"{report[what][f].get(n, float('nan')):9.2e}" for f in forms))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
