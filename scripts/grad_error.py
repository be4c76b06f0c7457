"""How far each conv_impl's bf16 gradients lie from float32, per parameter of the paper's SF network.

  python scripts/grad_error.py [--forms xla,matmul,implicit,chain] [--batch 8] [--impl auto|interpret]
                               [--out FILE.json]

For every form: the gradient of a fixed random linear function of all of ``SFNetwork``'s outputs
(φ, the reconstruction, the reward, ψ, Bφ, Q) with respect to every parameter, with the network in
bf16 (``network.dtype``'s default), against the same gradient in float32 through XLA. The
reference has the form's own parameter layout (``kernel_layout='gemm'`` for implicit and chain),
and every form starts from the same initial values (each layout draws the same hwio kernels).
Printed and written per leaf: ||g - g_ref|| / ||g_ref||; and the same for every output (φ, the
reconstruction, ψ, Q, ...) of the forward pass, which is also what acting and the tests compute
(``--batch 80``: the acting batch of the published runs, whose rows fill no whole tile, unlike 64).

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

from sfjax.agent import implicit_gemm, networks as nets

FORMS = {"xla": "hwio", "matmul": "hwio", "implicit": "gemm", "chain": "gemm"}


def grads(form: str, dtype, impl: str, obs, cot, key):
  """(d<cot, outputs>/d params, outputs) of one form, its kernels in ``impl`` (see the module doc)."""
  net = nets.SFNetwork(dtype=dtype, conv_impl=form, kernel_layout=FORMS[form], num_tasks=2)
  params = net.init(key, obs)
  def loss(p):
    out = {k: o.astype(jnp.float32) for k, o in net.apply(p, obs).items()}
    return sum(jnp.vdot(cot[k], o) for k, o in out.items()), out
  saved, implicit_gemm.AUTO_IMPL = implicit_gemm.AUTO_IMPL, None if impl == "auto" else impl
  try:
    return jax.jit(jax.grad(loss, has_aux=True))(params)
  finally:
    implicit_gemm.AUTO_IMPL = saved


def rel_errors(tree, ref) -> dict:
  """{leaf path: ||a - b|| / ||b||} of two trees of one structure (b the reference)."""
  out = {}
  for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(tree)[0], jax.tree_util.tree_leaves(ref)):
    a = a.astype(jnp.float32)
    out[jax.tree_util.keystr(path)] = float(jnp.linalg.norm(a - b) / jnp.maximum(jnp.linalg.norm(b), 1e-30))
  return out


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--forms", default="xla,matmul,implicit,chain")
  p.add_argument("--batch", type=int, default=8)
  p.add_argument("--impl", default="auto", choices=("auto", "interpret"))
  p.add_argument("--out", default=None)
  args = p.parse_args(argv)
  forms = args.forms.split(",")
  bad = [f for f in forms if f not in FORMS]
  if bad:
    print(f"grad_error: unknown form(s) {', '.join(bad)}; valid: {', '.join(FORMS)}", file=sys.stderr)
    return 2
  k_obs, k_init, k_cot = jax.random.split(jax.random.PRNGKey(0), 3)
  obs = jax.random.uniform(k_obs, (args.batch, 64, 64, 4))
  shapes = jax.eval_shape(nets.SFNetwork(num_tasks=2).init_with_output, k_init, obs)[0]
  leaves, tree = jax.tree_util.tree_flatten(shapes)
  cot = jax.tree_util.tree_unflatten(tree, [jax.random.normal(k, s.shape) for k, s in
                                            zip(jax.random.split(k_cot, len(leaves)), leaves)])
  report = dict(device=jax.devices()[0].device_kind, batch=args.batch, impl=args.impl,
                command="python scripts/grad_error.py " + " ".join(argv if argv is not None else sys.argv[1:]),
                forms={}, outputs={})
  refs = {}
  for form in forms:
    layout = FORMS[form]
    if layout not in refs:  # float32 through XLA, in this layout; full precision (a GPU's default is TF32)
      with jax.default_matmul_precision("highest"):
        refs[layout] = grads("xla" if layout == "hwio" else "implicit", jnp.float32, "xla", obs, cot, k_init)
    g, out = grads(form, jnp.bfloat16, args.impl, obs, cot, k_init)
    report["forms"][form] = rel_errors(g, refs[layout][0])
    report["outputs"][form] = rel_errors(out, refs[layout][1])
  for what, title in (("outputs", "output"), ("forms", "parameter gradient")):
    print(f"{title:50s} " + " ".join(f"{f:>9s}" for f in forms))
    for n in report[what][forms[0]]:
      print(f"{n:50s} " + " ".join(f"{report[what][f].get(n, float('nan')):9.2e}" for f in forms))
  if args.out:
    with open(args.out, "w") as f:
      json.dump(report, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
