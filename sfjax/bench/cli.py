"""Benchmarks: ``python -m sfjax.bench env`` (and ``train``), a table on stdout and JSON records.

Each record is ``{"value", "unit", "device", "jax", "n", "maze", "command", "date"}`` under a
benchmark name; ``--out FILE`` merges the records into FILE (e.g. docs/results/bench.json), so one
file keeps the latest figure of every benchmark. Timings: compile and one warm-up call first, then
the median of ``--reps`` timed calls, each ended by ``block_until_ready``.

    python -m sfjax.bench env --maze map3 --n 16384,4096 --n-ref 1024 --out docs/results/bench.json

env: ``env.step`` (physics substeps + render + reward + frame stack + auto-reset, the default
renderer; ``env.step.n<N>`` for the other ``--n``), ``env.physics`` (the substeps alone),
``env.render.fused`` (the default fused caster, ``renderer="columns"``), ``env.render.fused_pixels``
(the per-pixel slab caster, ``renderer="fused"``), ``env.render.mjx_ray`` (the reference) and their
ratios (``sfjax/bench/env_bench.py``). train: see ``sfjax/bench/train_bench.py``. eval: a transfer
stage's periodic tests one after another against one program for all (``sfjax/bench/eval_bench.py``).
``python -m sfjax.bench`` runs ``main`` (``sfjax/bench/__main__.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax

from sfjax.bench.env_bench import bench_env
from sfjax.bench.records import record, timeit


def _env_all(args, command, ns):
    """bench_env at ns[0] (the plain names), then the env step alone at every other N."""
    yield from bench_env(args, command)
    for n in ns[1:]:
        more = argparse.Namespace(**{**vars(args), "n": n, "only": "env.step"})
        for name, r in bench_env(more, command):
            yield f"{name}.n{n}", r


def bench_train(args, command):
    from sfjax.bench import train_bench

    return train_bench.run(args, command, record, timeit)


def bench_eval(args, command):
    from sfjax.bench import eval_bench

    return eval_bench.run(args, command, record, timeit)


def _literal(v: str):
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(v.lower(), v)


# implicit_gemm's launch constants that --kernel may set (read when a kernel is traced)
KERNEL_KNOBS = (
    "BLOCK_M",
    "BLOCK_N",
    "BLOCK_K",
    "NUM_WARPS",
    "NUM_STAGES",
    "DW_NUM_STAGES",
    "DW_BLOCK_K",
    "DW_BLOCK_N",
    "DW_NUM_WARPS",
    "DW_SHIFTS_TOGETHER",
    "DW_ROWS_PER_SPLIT",
    "DW_MIN_PROGRAMS",
    "DW_MAX_SPLITS",
)


def _kernel_knobs(items) -> dict:
    """--kernel NAME=INT pairs, checked, and set on implicit_gemm (before any trace)."""
    from sfjax.kernels import implicit_gemm

    out = {}
    for kv in items:
        name, _, value = kv.partition("=")
        if name not in KERNEL_KNOBS:
            raise SystemExit(f"bench: --kernel: unknown {name!r}; valid: {', '.join(KERNEL_KNOBS)}")
        try:
            out[name] = int(value)
        except ValueError:
            raise SystemExit(f"bench: --kernel {name}: {value!r} is not an integer")
    for name, value in out.items():
        setattr(implicit_gemm, name, value)
    return out


def _net_value(v: str):
    if "," in v:  # widths: 16,32,32
        return tuple(_literal(x) for x in v.split(",") if x)
    return _literal(v)


def main(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m sfjax.bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("what", choices=["env", "train", "eval"])
    p.add_argument("--maze", default="map3")
    p.add_argument(
        "--n",
        default=None,
        help="batched envs (default 16384,4096 on GPU, 64 on CPU); a comma "
        "list (16384,4096) times everything at the first and env.step and env.physics at the others, "
        "named env.step.n4096 ...",
    )
    p.add_argument("--n-ref", type=int, default=0, help="envs for the slow mjx_ray reference (default: --n)")
    p.add_argument("--steps", type=int, default=10, help="env steps per timed rollout")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument(
        "--seeds",
        default="8",
        help="train: vmapped seeds K; a comma list (8,32) also times the "
        "update at the other K, named train.sf.updates_per_s.k32 ...",
    )
    p.add_argument("--updates", type=int, default=50, help="train: updates per timed call")
    p.add_argument("--breakdown", action="store_true", help="train: also time the parts of an update")
    p.add_argument(
        "--profile",
        default=None,
        metavar="DIR",
        help="train: write a profiler trace of the K-seed update to DIR and print its top kernels",
    )
    p.add_argument(
        "--unfused",
        action="store_true",
        help="train: also time the default network with "
        "agent.fused_update=false (two passes) and record the fused / unfused ratio",
    )
    p.add_argument(
        "--hlo", default=None, metavar="DIR", help="train: write the compiled HLO of the K-seed update to DIR"
    )
    p.add_argument(
        "--cost",
        action="store_true",
        help="train: also record the K-seed update's FLOPs and bytes as XLA counts them "
        "(the default network), and each variant's TFLOP/s at its measured rate",
    )
    p.add_argument("--no-chunks", action="store_true", help="train: skip the trainer-chunk env-steps/s records")
    p.add_argument(
        "--no-1seed",
        action="store_true",
        help="train: skip the one-seed update timings (the K-seed "
        "records alone: one compile less per variant, for a short device command)",
    )
    p.add_argument(
        "--num-envs",
        type=int,
        default=16,
        help="train: envs per seed of the trainer-chunk records; eval: the stage's acting envs",
    )
    p.add_argument(
        "--eval-envs", type=int, default=None, help="eval: the periodic test's envs (default: RunConfig().eval_envs)"
    )
    p.add_argument(
        "--eval-steps",
        type=int,
        default=None,
        help="eval: the periodic test's env steps (default: RunConfig().eval_steps, the paper's 5,000)",
    )
    p.add_argument(
        "--variants",
        default="all",
        help="train: comma list of DTYPE-IMPL[-gemm] update variants "
        "(float32-xla, bfloat16-xla, bfloat16-matmul, bfloat16-implicit; -gemm: network.kernel_layout=gemm, "
        "matmul and implicit, and bfloat16-chain-gemm; suffixes +cast: "
        "agent.weight_copy=false, the weights cast inside the update, +mu16: "
        "agent.adam_mu_dtype=bfloat16, and +sr (with +mu16): agent.adam_mu_rounding=stochastic) or 'all'",
    )
    p.add_argument(
        "--net",
        nargs="+",
        action="extend",
        default=[],
        metavar="KEY=VALUE",
        help="train: NetworkConfig overrides (default: the paper's network)",
    )
    p.add_argument(
        "--kernel",
        nargs="+",
        action="extend",
        default=[],
        metavar="NAME=INT",
        help="train: implicit_gemm launch constants set before anything is traced, for "
        "the implicit variants (e.g. DW_SHIFTS_TOGETHER=4 NUM_WARPS=8), the records "
        "named NAME@KNOB=V,...; valid: " + ", ".join(KERNEL_KNOBS),
    )
    p.add_argument("--out", default=None, help="merge the records into this JSON file")
    p.add_argument("--env", nargs="+", action="extend", default=[], metavar="KEY=VALUE", help="make_env overrides")
    p.add_argument("--only", default=None, help="env: run only benchmarks whose name contains this")
    args = p.parse_args(argv)
    args.env = {k: _literal(v) for k, v in (kv.split("=", 1) for kv in args.env)}
    args.net = {k: _net_value(v) for k, v in (kv.split("=", 1) for kv in args.net)}
    args.kernel = _kernel_knobs(args.kernel)
    # GPU default: the env step at 16,384 envs (the step's target rate is for N >= 4096) and at 4,096
    ns = (
        [int(x) for x in str(args.n).split(",")]
        if args.n is not None
        else ([16384, 4096] if jax.default_backend() == "gpu" else [64])
    )
    args.n = ns[0]
    command = "python -m sfjax.bench " + " ".join(sys.argv[1:] if argv is None else argv)
    recs = []
    print(f"{'benchmark':34s} {'value':>14s}  unit          n  device", flush=True)
    # Records arrive one by one and each is merged into --out at once: a run stopped half-way
    # (a device time limit) keeps every figure it had measured.
    benches = dict(
        env=lambda: _env_all(args, command, ns),
        train=lambda: bench_train(args, command),
        eval=lambda: bench_eval(args, command),
    )
    for name, r in benches[args.what]():
        if args.env:
            r["env_overrides"] = args.env
        if args.kernel:  # a tuning run: its own names, so merged into bench.json it replaces no default's record
            r["kernel_overrides"] = args.kernel
            name += "@" + ",".join(f"{k}={v}" for k, v in sorted(args.kernel.items()))
        if args.net:
            r["net_overrides"] = {k: list(v) if isinstance(v, tuple) else v for k, v in args.net.items()}
        recs.append((name, r))
        print(f"{name:34s} {r['value']:14,.1f}  {r['unit']:11s} {r['n']:5d}  {r['device']}", flush=True)
        if args.out:
            _merge(args.out, {name: r})
    if args.out:
        print(f"wrote {args.out}")


def _merge(path, recs: dict):
    data = {}
    if os.path.exists(path):
        with open(path) as f:
            data = json.load(f)
    data.update(recs)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, sort_keys=True)
    os.replace(tmp, path)  # never leave a half-written file
