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
ratios. train: see ``sfjax/agent/train_bench.py``. eval: a transfer stage's periodic tests one
after another against one program for all (``sfjax/agent/eval_bench.py``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', d.platform)}"


def timeit(fn, *args, reps: int = 5) -> float:
    """Median seconds of ``fn(*args)`` after a compile + warm-up call."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def record(name, value, unit, n, maze, command, **extra):
    rec = dict(
        value=float(value),
        unit=unit,
        device=device_name(),
        jax=jax.__version__,
        n=int(n),
        maze=maze,
        command=command,
        date=datetime.date.today().isoformat(),
    )
    rec.update(extra)
    return name, rec


def bench_env(args, command):
    import sfjax

    n, maze = args.n, args.maze
    over = {k: v for k, v in args.env.items() if k != "renderer"}
    make = lambda renderer: sfjax.make_env(maze, renderer=renderer, **over)
    default = sfjax.make_env(maze, **args.env)  # the renderers differ only in the caster: one mjx model
    rng = jax.random.PRNGKey(0)
    poses = jax.vmap(default.sample_pose)(jax.random.split(rng, n))
    data = jax.vmap(default._place)(poses)

    # The render: cast + shade to RGB, for every env's camera. Same states for both casters.
    def render_fn(env):
        return jax.jit(jax.vmap(env._render))

    want = lambda name: args.only is None or args.only in name
    if want("env.step"):  # the target first: the step with the default renderer (or --env renderer=)
        yield from _bench_step(args, command, default, rng, data)
        if default.config.renderer != "columns" and want("env.step.columns"):
            yield from _bench_step(args, command, make("columns"), rng, data, name="env.step.columns", physics=False)
    if want("env.render"):
        yield from _bench_render(args, command, make("fused"), make("mjx_ray"), make("columns"), data, render_fn)


def _bench_render(args, command, env_f, env_r, env_c, data, render_fn):
    """The issue's ``env.render.fused`` is the fused batched caster the env uses by default, the
    column caster (``renderer="columns"``: the per-pixel caster's images with the box work done
    once per image column); the per-pixel slab caster (``renderer="fused"``) is
    ``env.render.fused_pixels``; ``env.render.mjx_ray`` the reference. Each record names its
    ``renderer``; the ratios compare timings of this run on the same states."""
    n, maze = args.n, args.maze
    n_ref = min(n, args.n_ref) if args.n_ref else n
    t_col = timeit(render_fn(env_c), data, reps=args.reps)
    yield (
        record(
            "env.render.fused",
            n / t_col,
            "frames/s",
            n,
            maze,
            command,
            renderer="columns",
            image=env_c.config.image_size,
            boxes=int(env_c.scene.box_lo.shape[0]),
        )
    )
    t_pix = timeit(render_fn(env_f), data, reps=args.reps)
    yield (
        record(
            "env.render.fused_pixels",
            n / t_pix,
            "frames/s",
            n,
            maze,
            command,
            renderer="fused",
            image=env_f.config.image_size,
            boxes=int(env_f.scene.box_lo.shape[0]),
        )
    )
    t_ref = timeit(render_fn(env_r), jax.tree.map(lambda x: x[:n_ref], data), reps=max(1, args.reps // 2))
    yield (
        record(
            "env.render.mjx_ray",
            n_ref / t_ref,
            "frames/s",
            n_ref,
            maze,
            command,
            renderer="mjx_ray",
            image=env_r.config.image_size,
        )
    )
    ref = n_ref / t_ref
    yield (record("env.render.fused_over_mjx_ray", (n / t_col) / ref, "x", n, maze, command, renderer="columns"))
    yield (record("env.render.fused_pixels_over_mjx_ray", (n / t_pix) / ref, "x", n, maze, command, renderer="fused"))
    yield (record("env.render.fused_over_fused_pixels", t_pix / t_col, "x", n, maze, command))


def _bench_step(args, command, env_f, rng, data, name="env.step", physics=True):
    from sfjax.mazes import wrappers

    n, maze = args.n, args.maze
    # The full env step: physics substeps + render + reward + frame stack + auto-reset.
    venv = wrappers.batched(env_f)
    states = jax.jit(venv.reset)(jax.random.split(rng, n))
    t_steps = args.steps

    @jax.jit
    def rollout(s, key):
        def body(s, k):
            a = jax.random.randint(k, (n,), 0, env_f.num_actions)
            return venv.step(s, a), s.reward

        return jax.lax.scan(body, s, jax.random.split(key, t_steps))

    t_step = timeit(rollout, states, rng, reps=args.reps)
    yield (
        record(
            name,
            n * t_steps / t_step,
            "env-steps/s",
            n,
            maze,
            command,
            substeps=env_f.config.robot.substeps,
            obs=env_f.config.obs,
            renderer=env_f.config.renderer,
        )
    )
    if not physics:
        return

    # Physics alone (the substeps of one action), to show where the time goes.
    from sfjax.mazes import robot

    @jax.jit
    def physics(d, key):
        def body(d, k):
            a = jax.random.randint(k, (n,), 0, env_f.num_actions)
            d, _ = jax.vmap(
                lambda dd, aa, kk: robot.execute(env_f.mjx_model, dd, aa, kk, env_f.config.robot, env_f.robot_geom)
            )(d, a, jax.random.split(k, n))
            return d, None

        return jax.lax.scan(body, d, jax.random.split(key, t_steps))[0]

    t_phys = timeit(physics, data, rng, reps=args.reps)
    yield (
        record(
            "env.physics", n * t_steps / t_phys, "env-steps/s", n, maze, command, substeps=env_f.config.robot.substeps
        )
    )


def _env_all(args, command, ns):
    """bench_env at ns[0] (the plain names), then the env step alone at every other N."""
    yield from bench_env(args, command)
    for n in ns[1:]:
        more = argparse.Namespace(**{**vars(args), "n": n, "only": "env.step"})
        for name, r in bench_env(more, command):
            yield f"{name}.n{n}", r


def bench_train(args, command):
    from sfjax.agent import train_bench  # the agent issue's benchmark lives beside the trainer

    return train_bench.run(args, command, record, timeit)


def bench_eval(args, command):
    from sfjax.agent import eval_bench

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
        "--adam",
        default=None,
        help="train: comma list of agent.adam_impl values (optax, fused, "
        "pallas) to time with the default network, each against optax in the same run",
    )
    p.add_argument(
        "--hlo", default=None, metavar="DIR", help="train: write the compiled HLO of the K-seed update to DIR"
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
        "(float32-xla, bfloat16-xla, bfloat16-matmul, bfloat16-phase, bfloat16-subpixel, bfloat16-blocks, "
        "bfloat16-implicit; -gemm: network.kernel_layout=gemm, matmul and implicit; suffixes +cast: "
        "agent.weight_copy=false, the weights cast inside the update, +mu16: "
        "agent.adam_mu_dtype=bfloat16, +sr (with +mu16): agent.adam_mu_rounding=stochastic, "
        "+encmm: network.encoder_impl=matmul, and +conv2mm: "
        "network.encoder_impl=[chain,chain,matmul], phi's conv_2 alone as XLA's GEMM) or 'all'",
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
    # GPU default: the env step at 16,384 envs (the target is for N >= 4096) and at 4,096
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


if __name__ == "__main__":
    main()
