"""``python -m sfjax.bench train``: the trainer's own SF-RL update, timed.

What is timed is exactly what ``sfjax.agent.trainer`` runs, not a re-implementation:

* ``train.sf.updates_per_s.1seed`` / ``train.sf.updates_per_s`` (total over K vmapped seeds):
  ``SFLearner.update`` (replay sampling, the arrival-state rebuild, one Adam step on Eq. 6 for θ_ψ
  and one on Eq. 7 for θ_φ, θ_d, ω, the ψ⁻ schedule) in a ``lax.fori_loop`` on a TrainState
  whose replay was filled by real env steps on the maze. Paper network (Fig. 3) on 64x64x4
  frames, batch 64. One record per network variant (``float32-xla`` is the plain reference,
  then bf16 with XLA convolutions and bf16 with the GEMM layers of ``layers.py``); the untagged
  names are the ``NetworkConfig()`` default, the trainer's.
* with ``--unfused``, ``train.sf.updates_per_s[.1seed].unfused``: the same update with
  ``agent.fused_update=False`` (Eq. 6 and Eq. 7 as two passes on two batches), and
  ``train.sf.fused_over_unfused``, the K-seed ratio.
* with ``--breakdown``, ``train.sf.part.*``: the update's parts timed alone (see ``_breakdown``).
* with ``--cost``, ``train.sf.flops_per_update`` and ``train.sf.bytes_per_update``: one seed's share
  of the default network's K-seed update as XLA's cost analysis of the compiled program counts it on
  this backend (a GEMM's 2mnk; every variant does the same arithmetic, while its bytes differ), and
  ``train.sf.tflop_per_s[.VARIANT]``: each variant's K-seed rate times those FLOPs, the arithmetic
  rate to set against the card's peak (``train.sf.gb_per_s`` likewise for the default's bytes).
* with ``--hlo DIR``: the compiled HLO of the default K-seed update (``DIR/update_k<K>.hlo.txt.gz``;
  its fusion names are the profile's kernel names).
* with ``--profile DIR``: a JAX profiler trace of ``--updates`` K-seed updates in DIR and its
  per-kernel summary (``DIR/kernels.json``, the top 30 printed; ``sfjax.bench.profiling``).
* ``train.sf.env_steps_per_s`` (1 seed) and ``...{K}seeds`` (total): whole training chunks at the
  paper's ratio (``--num-envs`` per seed, default 16; one update every 4 env steps): acting, env step with render, replay
  writes and the updates due, with the default network (skipped with ``--no-chunks``).

Each timing is the median of ``--reps`` calls after one compile + warm-up call. ``--no-1seed``
skips every ``.1seed`` record (the K-seed ones alone, one compile less per variant: a shorter
device command where device time is short). A variant that fails (its kernels' first compile or
run on a GPU, out of memory) is named with its error and skipped, the others still timed; the
bench then exits with status 1.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import traceback

import jax
import jax.numpy as jnp
import numpy as np

from sfjax.agent.config import SF_RL_PAPER

FILL = 2048  # env steps of random play that fill the replay before updates are timed
# (dtype, conv_impl, kernel_layout): named dtype-impl, with -gemm for network.kernel_layout=gemm
VARIANTS = (
    ("float32", "xla", "hwio"),
    ("bfloat16", "xla", "hwio"),
    ("bfloat16", "matmul", "hwio"),
    ("bfloat16", "implicit", "hwio"),
    ("bfloat16", "matmul", "gemm"),
    ("bfloat16", "implicit", "gemm"),
    ("bfloat16", "chain", "gemm"),
)


# A variant name's suffixes, each an AgentConfig change, in any order (bfloat16-implicit-gemm+cast+mu16)
CAST = "+cast"  # agent.weight_copy=False (the weights cast inside the update)
MU16 = "+mu16"  # agent.adam_mu_dtype=bfloat16 (Adam's μ stored in bf16)
SR = "+sr"  # agent.adam_mu_rounding=stochastic (with +mu16: μ in bf16, rounded stochastically)
SUFFIXES = {CAST: ("weight_copy", False), MU16: ("adam_mu_dtype", "bfloat16"), SR: ("adam_mu_rounding", "stochastic")}


def split_variant(name: str):
    """``name`` -> (the network variant's name, {AgentConfig field: value} of its suffixes, in any order)."""
    agent = {}
    while True:
        suffix = next((x for x in SUFFIXES if name.endswith(x)), None)
        if suffix is None:
            return name, agent
        name = name[: -len(suffix)]
        key, value = SUFFIXES[suffix]
        agent[key] = value


def variant_name(dtype: str, impl: str, layout: str) -> str:
    return f"{dtype}-{impl}" + ("" if layout == "hwio" else f"-{layout}")


def _with_own_params(learner, ts, obs, key=None):
    """``ts`` with the parameters, ψ⁻ and Adam states of ``learner``'s network (another kernel
    layout has other shapes; drawn from ``key``, default PRNGKey(0)); the replay and everything
    else as they were."""
    params = learner.init_params(jax.random.PRNGKey(0) if key is None else key, obs)
    return ts.replace(
        params=params,
        target_params=learner.init_target(params),
        opt_state=learner.init_opt(params),
        compute_params=learner.working_copy(params),
    )


def _tree_broadcast(tree, k):
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (k,) + x.shape), tree)


def _chunks_per_s(stage, ts, reps):
    """Median seconds of one ``run_chunk`` (it donates its input, so the state is threaded)."""
    ts, _ = stage.run_chunk(ts)  # warm-up (compiled already)
    jax.block_until_ready(ts)
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        ts, m = stage.run_chunk(ts)
        jax.block_until_ready(ts)
        times.append(time.perf_counter() - t)
    return float(np.median(times)), ts


def run(args, command, record, timeit):
    """The records of ``python -m sfjax.bench train``, one by one (the module docstring lists them).
    A ``--variants`` entry that fails (its kernels' first compile or run on a GPU, out of memory) is
    named with its error and skipped; the others and the later records still come, and the bench
    then exits with status 1 naming what failed."""
    failed = []
    yield from _run(args, command, record, timeit, failed)
    if failed:
        raise SystemExit(
            f"bench train: variant(s) {', '.join(failed)} failed (their errors above); every other record was written"
        )


def _run(args, command, record, timeit, failed):
    import sfjax
    from sfjax.agent import trainer, update as U
    from sfjax.agent.config import AgentConfig, NetworkConfig, RunConfig

    maze = args.maze
    env = sfjax.make_env(maze, **args.env)
    seeds = [int(x) for x in str(args.seeds).split(",")]  # K, and more K timed as ...updates_per_s.k<K>
    K, reps, n_upd = seeds[0], args.reps, args.updates
    one_seed = not getattr(args, "no_1seed", False)  # --no-1seed: the K-seed records alone (one compile less each)
    default = NetworkConfig(**args.net)
    # Paper values otherwise; two task slots (a transfer run's ψ heads and replay). The replay holds
    # the FILL steps with room to spare: an update samples by index, so its cost does not depend on
    # the capacity, and the K-seed copies of the state must fit (100k transitions x 2 slots x 2
    # rings per seed ran out of memory at K=32 on an H100); 8 x FILL transitions of 64x64 frames
    # are still 67 MB per slot, more than the GPU's L2 cache, so sampling is not flattered.
    agent = AgentConfig(kind="sf_rl", learning_starts=FILL, max_tasks=2, replay_capacity=8 * FILL)
    run1 = RunConfig(num_envs=args.num_envs, chunk_steps=FILL, num_seeds=1)
    names = [variant_name(*v) for v in VARIANTS]
    chosen = names if args.variants == "all" else args.variants.split(",")
    bad = [v for v in chosen if split_variant(v)[0] not in names]
    if bad:
        raise SystemExit(
            f"bench train: unknown --variants {', '.join(bad)}; valid: {', '.join(names)}, all "
            "(each may end in " + ", ".join(f"{x}: agent.{k}={str(v).lower()}" for x, (k, v) in SUFFIXES.items()) + ")"
        )

    # A replay filled by the trainer itself: one chunk of FILL env steps, no update due yet.
    stage = trainer.make_stage(agent, default, run1, env, 0)
    t0 = time.perf_counter()
    ts, _ = stage.run_chunk(stage.init(jax.random.PRNGKey(0)))
    jax.block_until_ready(ts)
    print(f"filled replay with {FILL} env steps (compile included) in {time.perf_counter() - t0:.1f} s", flush=True)

    def updates(learner, vmapped):
        """``n_upd`` updates of one seed's state, or (``vmapped``) of states stacked over seeds: a K
        of 1 is one seed vmapped, as the K-seed records' states are stacked whatever K is."""
        upd = jax.vmap(learner.update) if vmapped else learner.update

        def many(t):
            return jax.lax.fori_loop(0, n_upd, lambda i, t: upd(t)[0], t)

        return jax.jit(many)

    base = (default.dtype, default.conv_impl, default.kernel_layout)

    def variant(name):
        """One ``--variants`` entry's records (1 seed, then each K); returns the K-seed rate where it
        is the default network, else None."""
        net_name, changes = split_variant(name)
        dtype, impl, layout = next(v for v in VARIANTS if variant_name(*v) == net_name)
        net = dataclasses.replace(default, dtype=dtype, conv_impl=impl, kernel_layout=layout)
        agent_v = dataclasses.replace(agent, **changes)
        learner = U.SFLearner(agent_v, trainer.build_model(agent_v, net, env), 0)
        is_base = (dtype, impl, layout) == base and agent_v == agent and net == default
        tags = ["." + name] + ([""] if is_base else [])
        extra = dict(batch=agent.batch_size, dtype=dtype, conv_impl=impl, obs=list(env.observation_shape))
        if layout != "hwio":
            extra["kernel_layout"] = layout
        extra.update({k: v for k, v in changes.items() if getattr(agent, k) != v})
        vts = learner.kept(ts) if layout == default.kernel_layout else _with_own_params(learner, ts, stage._dummy_obs)
        if one_seed:
            t1 = timeit(updates(learner, False), vts, reps=reps)
            for tag in tags:
                yield (record(f"train.sf.updates_per_s.1seed{tag}", n_upd / t1, "updates/s", 1, maze, command, **extra))
            print(f"  {name}: 1 seed {n_upd / t1:,.0f} updates/s", flush=True)
        got = None
        for i, k in enumerate(seeds):
            tk = timeit(updates(learner, True), _tree_broadcast(vts, k), reps=reps)
            if i == 0:  # the K-seed rate; the default's is returned (agent.fused_update, the default)
                rates[name] = k * n_upd / tk
                got = rates[name] if is_base else None
            for tag in tags:
                yield (
                    record(
                        f"train.sf.updates_per_s{tag}" + (f".k{k}" if i else ""),
                        k * n_upd / tk,
                        "updates/s",
                        k,
                        maze,
                        command,
                        seeds=k,
                        **extra,
                    )
                )
            print(f"  {name}: {k} seeds {k * n_upd / tk:,.0f} updates/s in total", flush=True)
        return got

    fused_k = None
    rates = {}  # variant -> its K-seed updates/s (for --cost)
    # in the order asked for: where a device command may be cut short, the first ones come back
    for name in chosen:
        try:
            got = yield from variant(name)
        except Exception as e:  # noqa: BLE001 -- one variant's failure must not cost the others' times
            # (a kernel's first compile or run on a GPU, an out-of-memory): say which and go on
            failed.append(name)
            traceback.print_exc()
            first = (str(e).strip().splitlines() or [""])[0][:300]
            print(f"  {name}: FAILED, no record: {type(e).__name__}: {first}", flush=True)
            continue
        if got is not None:
            fused_k = got

    if getattr(args, "cost", False):
        yield from _cost(agent, default, env, ts, K, rates, fused_k, maze, command, record)

    if getattr(args, "unfused", False):  # the reference: the two SGD steps as two passes
        # the two passes are the paper's update: its form (a target copy of ψ alone, no Q loss)
        agent_u = dataclasses.replace(agent, fused_update=False, **SF_RL_PAPER)
        learner = U.SFLearner(agent_u, trainer.build_model(agent_u, default, env), 0)
        full = isinstance(ts.target_params, dict) and "phi" in ts.target_params
        ts_u = ts.replace(target_params=ts.target_params["psi"]) if full else ts
        extra = dict(batch=agent.batch_size, dtype=default.dtype, conv_impl=default.conv_impl, fused_update=False)
        if one_seed:
            t1 = timeit(updates(learner, False), ts_u, reps=reps)
            yield record("train.sf.updates_per_s.1seed.unfused", n_upd / t1, "updates/s", 1, maze, command, **extra)
        tk = timeit(updates(learner, True), _tree_broadcast(ts_u, K), reps=reps)
        yield record("train.sf.updates_per_s.unfused", K * n_upd / tk, "updates/s", K, maze, command, seeds=K, **extra)
        if fused_k is not None:
            yield record("train.sf.fused_over_unfused", fused_k / (K * n_upd / tk), "x", K, maze, command, seeds=K)
        print(
            "  unfused: "
            + (f"1 seed {n_upd / t1:,.0f}, " if one_seed else "")
            + f"{K} seeds {K * n_upd / tk:,.0f} updates/s",
            flush=True,
        )

    if getattr(args, "hlo", None):  # the K-seed update as XLA compiled it (fusion names = the profile's)
        import gzip

        learner = U.SFLearner(agent, trainer.build_model(agent, default, env), 0)
        text = updates(learner, True).lower(_tree_broadcast(ts, K)).compile().as_text()
        os.makedirs(args.hlo, exist_ok=True)
        path = os.path.join(args.hlo, f"update_k{K}.hlo.txt.gz")
        with gzip.open(path, "wt", encoding="utf-8") as f:
            f.write(text)
        print(f"compiled HLO of the {K}-seed update: {path}", flush=True)

    if getattr(args, "profile", None):  # a trace of the default variant's K-seed updates
        from sfjax.bench import profiling

        learner = U.SFLearner(agent, trainer.build_model(agent, default, env), 0)
        fn, tk_state = updates(learner, True), _tree_broadcast(ts, K)
        jax.block_until_ready(fn(tk_state))  # compiled and warm outside the trace
        with profiling.trace(args.profile):
            jax.block_until_ready(fn(tk_state))
        rows = profiling.summarise(args.profile)
        with open(os.path.join(args.profile, "kernels.json"), "w", encoding="utf-8") as f:
            json.dump(
                dict(
                    command=command,
                    seeds=K,
                    updates=n_upd,
                    dtype=default.dtype,
                    conv_impl=default.conv_impl,
                    kernels=rows,
                ),
                f,
                indent=1,
            )
        print(f"profile of {n_upd} updates x {K} seeds ({args.profile}/kernels.json):")
        print(profiling.table(rows[:30]), flush=True)
        del tk_state

    if args.breakdown:
        yield from _breakdown(args, command, record, timeit, agent, default, env, ts, K)
        for dtype, impl, layout in VARIANTS:  # the decoder alone under every other variant asked for
            if (
                variant_name(dtype, impl, layout) in {split_variant(c)[0] for c in chosen}
                and (dtype, impl, layout) != base
            ):
                net = dataclasses.replace(default, dtype=dtype, conv_impl=impl, kernel_layout=layout)
                yield from _breakdown(
                    args,
                    command,
                    record,
                    timeit,
                    agent,
                    net,
                    env,
                    ts,
                    K,
                    only=("decoder",),
                    tag="." + variant_name(dtype, impl, layout),
                )

    if getattr(args, "no_chunks", False):
        return
    # Whole chunks at the paper's ratio: the filled state continues with updates due from now on.
    sec, ts = _chunks_per_s(stage, ts, reps)
    extra = dict(
        num_envs=args.num_envs, update_every=agent.update_every, dtype=default.dtype, conv_impl=default.conv_impl
    )
    chunk = stage.iterations * args.num_envs  # env steps per seed of one chunk
    yield (record("train.sf.env_steps_per_s", chunk / sec, "env-steps/s", 1, maze, command, **extra))
    # free the one-seed state before the K-seed stage; rebound, not deleted: ``variant`` closes over ts
    ts = None
    runk = dataclasses.replace(run1, num_seeds=K)
    stage_k = trainer.make_stage(agent, default, runk, env, 0)
    tsk, _ = stage_k.run_chunk(stage_k.init(jax.random.PRNGKey(0)))
    sec, tsk = _chunks_per_s(stage_k, tsk, reps)
    yield (
        record(f"train.sf.env_steps_per_s.{K}seeds", K * chunk / sec, "env-steps/s", K, maze, command, seeds=K, **extra)
    )


def _cost(agent, net, env, ts, K, rates, base_rate, maze, command, record):
    """``--cost``: the default network's K-seed update (one vmapped call) as XLA's cost analysis of
    the compiled program counts it, per seed, and each timed variant's arithmetic rate."""
    from sfjax.agent import trainer, update as U

    learner = U.SFLearner(agent, trainer.build_model(agent, net, env), 0)
    compiled = jax.jit(jax.vmap(learner.update)).lower(_tree_broadcast(learner.kept(ts), K)).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost  # a list of one dict on older jax
    flops, nbytes = float(cost["flops"]) / K, float(cost["bytes accessed"]) / K
    extra = dict(batch=agent.batch_size, dtype=net.dtype, conv_impl=net.conv_impl, seeds=K, counted_by="xla")
    yield record("train.sf.flops_per_update", flops, "FLOP", K, maze, command, **extra)
    yield record("train.sf.bytes_per_update", nbytes, "bytes", K, maze, command, **extra)
    print(f"  cost: {flops / 1e9:.2f} GFLOP and {nbytes / 1e6:.1f} MB a seed's update (XLA's count)", flush=True)
    for name, rate in rates.items():
        yield record(f"train.sf.tflop_per_s.{name}", rate * flops / 1e12, "TFLOP/s", K, maze, command, seeds=K)
        print(f"  {name}: {rate * flops / 1e12:.1f} TFLOP/s at {rate:,.0f} updates/s", flush=True)
    if base_rate is not None:
        yield record("train.sf.tflop_per_s", base_rate * flops / 1e12, "TFLOP/s", K, maze, command, seeds=K)
        yield record("train.sf.gb_per_s", base_rate * nbytes / 1e9, "GB/s", K, maze, command, seeds=K)


def _breakdown(args, command, record, timeit, agent, net, env, ts, K, only=None, tag=""):
    """Where an update's time goes: its parts timed alone (same batches, same network), 1 seed and
    K seeds. ``train.sf.part.<name>[.Kseeds]`` in calls/s (with K seeds, one call is the part of
    all K seeds, vmapped). ``python -m sfjax.bench train --breakdown``:

      sample    the three replay batches of an update (transitions, reward data, arrival frames)
      eq6       value_and_grad of Eq. 6 w.r.t. θ_ψ (two encoder passes, ψ heads), no optimiser
      eq7       value_and_grad of Eq. 7 w.r.t. θ_φ, θ_d, ω (encoder + decoder forward and backward)
      fused     both gradients from one pass on one batch (``SFLearner.fused_grads``, the default)
      decoder   forward + backward of the decoder alone on a batch of φ
      adam      the two clipped Adam steps (moments read and written) on gradients shaped like the
                parameters
    """
    import optax
    from sfjax.agent import replay as replay_lib, trainer, update as U

    learner = U.SFLearner(agent, trainer.build_model(agent, net, env), 0)
    model, B, n = learner.model, agent.batch_size, args.updates
    if net.kernel_layout != "hwio":  # ts holds the default network's (hwio) parameters
        ts = _with_own_params(learner, ts, jnp.zeros((1,) + tuple(env.observation_shape), ts.replay.frames.dtype))
    else:  # and its working copy (none for another dtype)
        ts = learner.kept(ts)

    def batches(t, key):
        k1, k2 = jax.random.split(key)
        tr = replay_lib.sample(t.replay, k1, B)
        tr = U.with_arrival(tr, t.next_frames)
        rb = U.arrival_reward_data(replay_lib.sample(t.replay, k2, B), t.next_frames)
        return tr, rb

    def part_eq6(t, key):
        tr, _ = batches(t, key)
        fwd = learner.forward_params(t)
        return jax.grad(learner._sf_loss)(fwd["psi"], fwd, t.target_params, t.memory, tr, t.hp["gamma"])

    def part_eq7(t, key):
        _, rb = batches(t, key)
        fwd = learner.forward_params(t)
        train_p = {k: fwd[k] for k in learner.feat_keys}
        return jax.grad(lambda p: learner._feat_loss(p, fwd, t.memory, rb, None, t.hp)[0])(train_p)

    def part_decoder(t, key):
        phi = jax.random.normal(key, (B, net.feature_dim))
        fwd = learner.forward_params(t)
        f = lambda p: jnp.sum(
            model.apply({"params": {**fwd, "decoder": p}}, phi, method=model.decode).astype(jnp.float32) ** 2
        )
        return jax.grad(f)(fwd["decoder"])

    def part_adam(t, key):
        # The two clipped Adam steps on the TrainState's own optimiser states (their moments are
        # read and written, as in the update), gradients shaped like the parameters.
        feat = {k: t.params[k] for k in learner.feat_keys}
        out = []
        for name, p in (("sf", t.params["psi"]), ("feat", feat)):
            u, state = learner.tx.update(jax.tree_util.tree_map(lambda x: x * 1e-3, p), t.opt_state[name], p)
            out.append((optax.apply_updates(p, u), state))
        return out

    def part_fused(t, key):
        tr, _ = batches(t, key)
        return learner.fused_grads(learner.forward_params(t), t.target_params, t.memory, tr, None, t.hp)

    parts = dict(sample=batches, eq6=part_eq6, eq7=part_eq7, fused=part_fused, decoder=part_decoder, adam=part_adam)
    for name, fn in parts.items():
        if only is not None and name not in only:
            continue
        for k in (1, K):
            one = fn if k == 1 else jax.vmap(fn)

            def many(t, one=one, k=k):
                keys = jax.random.split(jax.random.PRNGKey(0), n * k).reshape((n, k, 2) if k > 1 else (n, 2))

                def body(i, acc):
                    out = one(t, keys[i])
                    return acc + sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree_util.tree_leaves(out)) * 0.0

                return jax.lax.fori_loop(0, n, body, jnp.zeros(()))

            tsk = ts if k == 1 else _tree_broadcast(ts, k)
            sec = timeit(jax.jit(many), tsk, reps=args.reps)
            ktag = "" if k == 1 else f".{k}seeds"
            yield record(
                f"train.sf.part.{name}{ktag}{tag}",
                n / sec,
                "calls/s",
                k,
                args.maze,
                command,
                dtype=net.dtype,
                conv_impl=net.conv_impl,
                batch=B,
            )
