"""``python -m sfjax.bench eval``: a transfer stage's periodic tests, one after another and together.

    python -m sfjax.bench eval --maze map1,map2 --reps 3 --out docs/results/bench.json

The last stage of the task whose stages are ``--maze`` (stage k = len - 1, which tests tasks
0..k at every test point) is built as the trainer builds it (SF-RL-Transfer, the paper network
unless ``--net``; ``--num-envs`` acting envs, the periodic test's ``--eval-envs`` and
``--eval-steps``, default ``RunConfig()``'s, the paper's 5,000 steps over 64 envs), and its
untrained state tests every task:

* ``eval.alone``: seconds of ``Stage.evaluate(ts, key_i, i)`` for i = 0..k, one program per task
  run one after another (what the trainer runs);
* ``eval.together``: seconds of ``Stage.evaluate_tasks(ts, keys, 0..k)``, one program whose loop
  steps every task's envs;
* ``eval.alone_over_together``: the ratio (> 1: together is faster), from the same run.

Both give the same numbers (tests/test_trainer.py); the bench also checks that before it times.
An untrained policy mostly fails, so every test runs to the window's end plus the step limit:
the longest a test takes. Each timing is the median of ``--reps`` calls after a compile and a
warm-up call. The replay (which no test reads) is kept small: its size does not change a test.
"""

from __future__ import annotations

import jax
import numpy as np


def run(args, command, record, timeit):
    import sfjax
    from sfjax.agent import trainer
    from sfjax.agent.config import AgentConfig, NetworkConfig, RunConfig

    maps = [m for m in str(args.maze).split(",") if m]
    if len(maps) < 2:
        raise SystemExit(
            f"bench eval: --maze needs the stages of a transfer task, at least two maps "
            f"(e.g. map1,map2), got {args.maze!r}"
        )
    envs = [sfjax.make_env(m, **args.env) for m in maps]
    k = len(maps) - 1
    net = NetworkConfig(**args.net)
    agent = AgentConfig(
        kind="sf_rl", transfer="sf_transfer", max_tasks=max(2, k + 1), replay_capacity=16 * args.num_envs
    )
    eval_envs = args.eval_envs or RunConfig().eval_envs
    eval_steps = args.eval_steps or RunConfig().eval_steps
    run_cfg = RunConfig(num_envs=args.num_envs, eval_envs=eval_envs, eval_steps=eval_steps, num_seeds=1)
    ts = None
    for i, env in enumerate(envs):  # stage i from stage i - 1, as sfjax.train chains them
        stage = trainer.make_stage(agent, net, run_cfg, env, i, old_envs=envs[:i])
        ts = stage.init(jax.random.PRNGKey(i), ts)
    tasks = list(range(k + 1))
    keys = [jax.random.PRNGKey(100 + i) for i in tasks]

    alone = lambda: [stage.evaluate(ts, keys[i], i) for i in tasks]  # (host values: each has run)
    together = lambda: stage.evaluate_tasks(ts, keys, tasks)
    a, b = alone(), together()
    for i in tasks:  # the two ways must agree before their times mean anything
        for key in b[i]:
            np.testing.assert_allclose(a[i][key], b[i][key], rtol=1e-6, err_msg=f"task {i} {key}")
    episodes = [b[i]["episodes"] for i in tasks]
    t_alone, t_together = timeit(alone, reps=args.reps), timeit(together, reps=args.reps)
    maze = ",".join(maps)
    extra = dict(
        tasks=len(tasks),
        eval_envs=eval_envs,
        eval_steps=eval_steps,
        episodes=episodes,
        dtype=net.dtype,
        conv_impl=net.conv_impl,
    )
    print(
        f"  {len(tasks)} tests of {eval_envs} envs: one after another {t_alone:.3f} s, together {t_together:.3f} s",
        flush=True,
    )
    yield record("eval.alone", t_alone, "s", eval_envs, maze, command, **extra)
    yield record("eval.together", t_together, "s", eval_envs, maze, command, **extra)
    yield record("eval.alone_over_together", t_alone / t_together, "x", eval_envs, maze, command, **extra)
