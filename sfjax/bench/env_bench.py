"""``python -m sfjax.bench env``: the env step, its physics and the renderers, timed.

``env.step`` (physics substeps + render + reward + frame stack + auto-reset, the default
renderer; ``env.step.n<N>`` for the other ``--n``), ``env.physics`` (the substeps alone),
``env.render.fused`` (the default fused caster, ``renderer="columns"``), ``env.render.fused_pixels``
(the per-pixel slab caster, ``renderer="fused"``), ``env.render.mjx_ray`` (the reference) and their
ratios.
"""

from __future__ import annotations

import jax

from sfjax.bench.records import record, timeit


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
    if want("env.step"):  # the headline record first: the step with the default renderer (or --env renderer=)
        yield from _bench_step(args, command, default, rng, data)
        if default.config.renderer != "columns" and want("env.step.columns"):
            yield from _bench_step(args, command, make("columns"), rng, data, name="env.step.columns", physics=False)
    if want("env.render"):
        yield from _bench_render(args, command, make("fused"), make("mjx_ray"), make("columns"), data, render_fn)


def _bench_render(args, command, env_f, env_r, env_c, data, render_fn):
    """``env.render.fused`` is the fused batched caster the env uses by default, the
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
