"""How far each network form's bf16 SF-RL update lies from float32: the trainer's own update.

  python scripts/update_error.py [--maze map3] [--forms bfloat16-matmul,bfloat16-chain-gemm+mu16,...]
                                 [--at 1,10,50] [--impl auto|interpret] [--fill 2048] [--num-envs 16]
                                 [--seed 0] [--net KEY=VALUE ...] [--env KEY=VALUE ...] [--out FILE.json]

From one TrainState -- a replay filled by the trainer's own env steps on the maze (``--fill``
steps, ``python -m sfjax.bench train``'s state), the network's initial weights from one key (every
kernel layout draws the same values; ``--seed`` picks the state and the weights), one RNG, so that every form samples the same batches --
each form (``bench train``'s variant names, any dtype with any impl: dtype-impl[-gemm][+mu16[+sr]][+cast]) runs ``SFLearner.update``
n times, and so does the reference, ``float32-xla`` at full matmul precision. Printed and written,
per form and per n of ``--at``: ``||Δθ - Δθ_ref|| / ||Δθ_ref||``, Δθ the parameters' change since
the start, per group (φ, the decoder, ω, ψ, B; the gemm layouts' kernels put back in
[kh, kw, cin, cout]; written per leaf too, ``delta_rel_leaf``), and each update's losses against
the reference's (the largest relative difference up to n). And per pair of forms, ``pairs``:
``||Δθ_A - Δθ_B|| / ||Δθ_ref||``, the forms' distance from each other on the same scale.

This is grad_error.py's question asked of the update itself, with the real losses (Eq. 6, Eq. 7),
batches and Adam: whether a form's bf16 steps go where float32's go as well as the default
form's do. Adam's first steps are about lr x sign(g), so at n = 1 every gradient entry whose sign
rounding flips counts; later n average that out. ``--impl interpret`` runs the Pallas kernels in
the interpreter on any backend (``implicit_gemm.AUTO_IMPL``); ``auto`` runs them on a GPU and
XLA's reference form elsewhere.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

import sfjax
from sfjax import bench
from sfjax.agent import trainer, update as U
from sfjax.bench import train_bench
from sfjax.kernels import conv, implicit_gemm
from sfjax.agent.config import CONV_IMPLS, GEMM_LAYOUT_IMPLS, AgentConfig, NetworkConfig, RunConfig

REFERENCE = "float32-xla"


def group_errors(delta, ref, scale=None) -> dict:
    """{group: ||delta - ref|| / ||scale||} over each top-level parameter collection (``scale``
    defaults to ``ref``; the pairwise table passes the float32 reference's change, so that two
    forms' distance from each other reads on the same scale as each one's from float32)."""
    scale = ref if scale is None else scale
    out = {}
    for g in ref:
        num = sum(
            float(jnp.sum((a - b) ** 2))
            for a, b in zip(jax.tree_util.tree_leaves(delta[g]), jax.tree_util.tree_leaves(ref[g]))
        )
        den = sum(float(jnp.sum(b**2)) for b in jax.tree_util.tree_leaves(scale[g]))
        out[g] = float(np.sqrt(num / den)) if den > 0 else None
    return out


def leaf_errors(delta, ref) -> dict:
    """{parameter path: ||delta - ref|| / ||ref||}, leaf by leaf (which layer a group's error is in)."""
    flat = jax.tree_util.tree_flatten_with_path(ref)[0]
    return {
        jax.tree_util.keystr(path): (
            float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b)) if float(jnp.linalg.norm(b)) > 0 else None
        )
        for (path, b), a in zip(flat, jax.tree_util.tree_leaves(delta))
    }


def parse_form(name):
    """'bfloat16-chain-gemm+mu16' -> (dtype, conv_impl, kernel_layout, {AgentConfig changes});
    None if it names no dtype, conv_impl or valid layout (any dtype with any impl, unlike bench's list)."""
    net_name, changes = train_bench.split_variant(name)
    dtype, _, impl = net_name.partition("-")
    layout = "gemm" if impl.endswith("-gemm") else "hwio"
    impl = impl[: -len("-gemm")] if layout == "gemm" else impl
    ok = dtype in ("float32", "bfloat16") and impl in CONV_IMPLS and (layout == "hwio" or impl in GEMM_LAYOUT_IMPLS)
    return (dtype, impl, layout, changes) if ok else None


def trajectory(name, base_agent, base_net, env, ts0, obs, at, like=None, seed=0):
    """Form ``name``'s parameter changes at every n of ``at`` (hwio, float32: ``like``, the hwio
    parameters' shapes; None for a form of that layout) and its losses per update."""
    dtype, impl, layout, changes = parse_form(name)
    net = dataclasses.replace(base_net, dtype=dtype, conv_impl=impl, kernel_layout=layout)
    agent = dataclasses.replace(base_agent, **changes)
    learner = U.SFLearner(agent, trainer.build_model(agent, net, env), 0)
    ts = train_bench._with_own_params(learner, ts0, obs, jax.random.PRNGKey(seed))
    like = ts.params if like is None else like
    hwio = lambda p: conv.tree_to_hwio(jax.tree_util.tree_map(lambda k: jnp.asarray(k, jnp.float32), p), like)
    start = hwio(ts.params)
    step = jax.jit(learner.update)
    deltas, losses = {}, []
    for n in range(1, max(at) + 1):
        ts, m = step(ts)
        losses.append({k: float(v) for k, v in m.items() if jnp.ndim(v) == 0})
        if n in at:
            deltas[n] = jax.tree_util.tree_map(lambda a, b: a - b, hwio(ts.params), start)
    return deltas, losses


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--maze", default="map3")
    p.add_argument(
        "--forms", default="bfloat16-matmul,bfloat16-implicit-gemm,bfloat16-chain-gemm,bfloat16-chain-gemm+mu16"
    )
    p.add_argument("--at", default="1,10,50", help="comma list of update counts to compare at")
    p.add_argument("--impl", default="auto", choices=("auto", "interpret"))
    p.add_argument("--fill", type=int, default=train_bench.FILL, help="env steps of random play in the replay")
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="the state's key: the replay's play, the batches, the "
        "network's initial weights (one state is one trajectory: other seeds give the spread)",
    )
    p.add_argument("--net", nargs="+", action="extend", default=[], metavar="KEY=VALUE", help="NetworkConfig overrides")
    p.add_argument("--env", nargs="+", action="extend", default=[], metavar="KEY=VALUE", help="make_env overrides")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    forms = args.forms.split(",")
    bad = [f for f in forms if parse_form(f) is None]
    if bad:
        p.error(
            f"--forms: unknown {', '.join(bad)}; a form is DTYPE-IMPL[-gemm][+mu16[+sr]][+cast], DTYPE float32 "
            f"or bfloat16, IMPL one of {', '.join(CONV_IMPLS)}, -gemm with {', '.join(GEMM_LAYOUT_IMPLS)}"
        )
    try:
        at = sorted({int(x) for x in args.at.split(",")})
    except ValueError:
        p.error(f"--at: {args.at!r} is not a comma list of integers")
    if at[0] < 1:
        p.error("--at: update counts start at 1")
    if args.fill % args.num_envs:
        p.error(f"--fill {args.fill} is not a multiple of --num-envs {args.num_envs}")
    env_kw = {k: bench._literal(v) for k, v in (kv.split("=", 1) for kv in args.env)}
    base_net = NetworkConfig(**{k: bench._net_value(v) for k, v in (kv.split("=", 1) for kv in args.net)})

    env = sfjax.make_env(args.maze, **env_kw)
    # bench train's state: two task slots, the replay filled by one chunk, no update yet
    agent = AgentConfig(kind="sf_rl", learning_starts=args.fill, max_tasks=2, replay_capacity=8 * args.fill)
    stage = trainer.make_stage(
        agent, base_net, RunConfig(num_envs=args.num_envs, chunk_steps=args.fill, num_seeds=1), env, 0
    )
    ts0, _ = stage.run_chunk(stage.init(jax.random.PRNGKey(args.seed)))
    obs = stage._dummy_obs

    with jax.default_matmul_precision("highest"):  # a GPU's float32 default is TF32
        saved, implicit_gemm.AUTO_IMPL = implicit_gemm.AUTO_IMPL, "xla"
        try:
            ref, ref_losses = trajectory(REFERENCE, agent, base_net, env, ts0, obs, at, seed=args.seed)
        finally:
            implicit_gemm.AUTO_IMPL = saved
    report = dict(
        command="python scripts/update_error.py " + " ".join(sys.argv[1:] if argv is None else argv),
        device=jax.devices()[0].device_kind,
        maze=args.maze,
        impl=args.impl,
        at=at,
        seed=args.seed,
        reference=REFERENCE,
        reference_losses=ref_losses,
        forms={},
        pairs={},
    )
    done = {}  # form -> its deltas, for the pairwise table

    def write():  # after every form: a run cut off by its timeout keeps the forms it finished
        if args.out:
            with open(args.out, "w", encoding="utf-8") as f:
                json.dump(report, f, indent=1)

    for form in forms:
        saved, implicit_gemm.AUTO_IMPL = implicit_gemm.AUTO_IMPL, None if args.impl == "auto" else args.impl
        try:
            deltas, losses = trajectory(form, agent, base_net, env, ts0, obs, at, like=ref[at[0]], seed=args.seed)
        finally:
            implicit_gemm.AUTO_IMPL = saved
        loss_rel = {}
        for n in at:
            worst = {}
            for a, b in zip(losses[:n], ref_losses[:n]):
                for k, v in b.items():
                    if k in a and v != 0:
                        worst[k] = max(worst.get(k, 0.0), abs(a[k] - v) / abs(v))
            loss_rel[n] = worst
        report["forms"][form] = dict(
            delta_rel={n: group_errors(deltas[n], ref[n]) for n in at},
            delta_rel_leaf={n: leaf_errors(deltas[n], ref[n]) for n in at},
            loss_rel=loss_rel,
            losses=losses,
        )
        # two forms' distance from each other, on float32's scale: where it is as large as each
        # one's distance from float32, the forms are two roundings, neither nearer float32's path
        for other, d in done.items():
            report["pairs"][f"{other} vs {form}"] = {n: group_errors(deltas[n], d[n], scale=ref[n]) for n in at}
        done[form] = deltas
        write()
    groups = list(ref[at[0]])
    cells = lambda e: " ".join(f"{e[g]:9.2e}" if e[g] is not None else f"{'-':>9s}" for g in groups)
    print(f"||Δθ - Δθ_ref|| / ||Δθ_ref|| against {REFERENCE} (full precision), impl {args.impl}")
    print(f"{'form':34s} {'n':>4s} " + " ".join(f"{g:>9s}" for g in groups) + "  worst loss rel")
    for form, r in report["forms"].items():
        for n in at:
            e = r["delta_rel"][n]
            worst = max(r["loss_rel"][n].values(), default=float("nan"))
            print(f"{form:34s} {n:4d} " + cells(e) + f"  {worst:9.2e}")
    if report["pairs"]:
        print("||Δθ_A - Δθ_B|| / ||Δθ_ref||, form against form")
        for pair, r in report["pairs"].items():
            for n in at:
                print(f"{pair:60s} {n:4d} " + cells(r[n]))
    write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
