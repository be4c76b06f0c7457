"""SF-RL against DQN on a paper map with lattice dynamics and small frames, on the CPU.

    PYTHONPATH=. JAX_PLATFORMS=cpu python scripts/bank_map.py --map map4 --steps 150000 --seeds 4 \
        --variants kind=dqn,kind=sf_rl --out docs/results/cpu_2026-12-24b/map4_bank.json

Why: on the GPU, SF-RL never learns Map4 while DQN does (RESULTS, "Map4 from scratch at 600,000
steps"), and each try there costs device time that is often not to be had. This runs the same
map, the same schedule and the same agents' losses at a size a 2-core CPU trains in minutes:

* the env is ``make_env(map, image_bank=M)``: the true lattice model of ``astar.transition``
  (stand, left, right, forward one cell; a blocked forward is a collision), each (cell,
  heading)'s frame drawn from M views rendered at jittered poses, the map's own rewards and step
  limit. Moves are the lattice's, so an episode's length and its arrivals match A*'s count.
  One difference matters to SF-RL alone: a collision leaves the robot where it was, so its next
  observation is drawn as standing still's is, and R(s_t) of Eq. 7 is not a function of s_t
  there (-1.0 or -0.04 for the same views). In the live MJX env the bumper stops the robot about
  0.25 m nearer the wall, which its newest frame shows. ``--env collision_reward=0.0`` removes
  that aliasing (and the penalty) as a control;
* the network is the tests' tiny one on 16 x 16 frames (``NET``), so its learning rate is higher
  than the paper's (``AGENT['lr']``);
* the schedule is the GPU runs' (``AGENT``): learning from 30,000 env steps, ε from 1.0 to 0.1 over
  100,000 more, one batch of 64 per 4 env steps, a replay of 100,000, the target copied every
  1,000 updates, γ = 0.99. Only the envs are fewer (16 a seed, the GPU runs 80).

Per variant (AgentConfig overrides joined by '+'), seeds vmapped in one program, it prints and
writes: the training episodes that ended at the goal per window of env steps, the periodic greedy
test's success rate (``--eval-every``), the final test (50 starts from run.test_seed),
scripts/q_diagnose.py's table at every lattice pose (``poses``), and for SF-RL its reward model
on the goal arrivals it retains (``diagnosis``, as scripts/goal_samples.py's).
"""
import argparse
import json
import pathlib
import sys
import time

import jax
import numpy as np

import sfjax
from sfjax.agent import trainer
from sfjax.agent.config import AgentConfig, RunConfig
from sfjax.mazes import astar

from goal_samples import NET  # scripts/, beside this file: the tests' tiny network
from goal_samples import diagnose as reward_model_at_goal
from q_diagnose import PoseDiagnosis

AGENT = dict(lr=2.5e-4, batch_size=64, gamma=0.99, target_update_every=1000, update_every=4,
             learning_starts=30000, replay_capacity=100000, eps_decay_steps=100000, eps_end=0.1,
             max_tasks=1)


def parse_variant(text: str) -> dict:
    """'kind=sf_rl+goal_samples=8+gamma=0.95' -> AgentConfig overrides, typed by the field's default."""
    defaults = AgentConfig()
    out = {}
    for kv in text.split("+"):
        if "=" not in kv:
            raise SystemExit(f"variant {text!r}: {kv!r} is not key=value")
        k, v = kv.split("=", 1)
        if not hasattr(defaults, k):
            raise SystemExit(f"variant {text!r}: {k!r} is not an AgentConfig field")
        d = getattr(defaults, k)
        out[k] = (v.lower() in ("1", "true")) if isinstance(d, bool) else type(d)(v)
    return out


def run_variant(env, over: dict, run: RunConfig, steps: int, window: int, eval_every: int, seed: int,
                pose_horizon=None) -> dict:
    t0 = time.time()
    stage = trainer.make_stage(AgentConfig(**{**AGENT, **over}), NET, run, env, 0)
    ts = stage.init(jax.random.PRNGKey(seed))
    arrivals, curve, next_eval = {}, [], eval_every
    while stage.env_steps(ts) < steps:
        ts, met = stage.run_chunk(ts)
        now = stage.env_steps(ts)
        w = (now - 1) // window
        n, sr = np.atleast_1d(met["episodes"]), np.atleast_1d(met["success_rate"])
        got = np.where(n > 0, np.round(n * np.nan_to_num(sr)), 0).astype(int)
        arrivals[w] = arrivals.get(w, 0) + got
        if now >= next_eval:
            ev = stage.evaluate(ts, jax.random.PRNGKey(10_000 + now), 0)
            curve.append(dict(env_steps=now, success_rate=[round(float(x), 3) for x in np.atleast_1d(ev["success_rate"])],
                              reward_mean=[round(float(x), 3) for x in np.atleast_1d(ev["reward_mean"])]))
            print(f"  {now}: test success {curve[-1]['success_rate']}, {time.time() - t0:.0f} s", flush=True)
            next_eval += eval_every
    rows = stage.final_test(ts, 0)
    rows = rows if isinstance(rows, list) else [rows]
    one = (lambda i: ts.params) if run.num_seeds == 1 else (lambda i: jax.tree_util.tree_map(lambda x: x[i], ts.params))
    table = PoseDiagnosis(env, stage.learner.model, stage.agent.gamma, horizon=pose_horizon)
    poses = [table(one(i)) for i in range(run.num_seeds)]
    # SF-RL: R̂ = φᵀω on the retained goal arrivals (target +1) and on other arrival states
    diag = ([reward_model_at_goal(stage, ts, env, i) for i in range(run.num_seeds)]
            if stage.agent.kind == "sf_rl" else [])
    return dict(successes=[int(r["successes"]) for r in rows], reward_mean=[round(float(r["reward_mean"]), 3) for r in rows],
                curve=curve, poses=poses, diagnosis=diag,
                arrivals={f"{w * window}-{(w + 1) * window}": [int(x) for x in v] for w, v in sorted(arrivals.items())},
                seconds=round(time.time() - t0, 1))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", default="map4", help=f"one of {', '.join(sfjax.registered())}")
    p.add_argument("--image-bank", type=int, default=4,
                   help="views per (cell, heading); 0: the live MJX env (its physics, collisions seen in the frames)")
    p.add_argument("--image-size", type=int, default=16)
    p.add_argument("--env", default="", help="EnvConfig overrides joined by '+', e.g. collision_reward=0.0")
    p.add_argument("--steps", type=int, default=150000)
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--variants", default="kind=dqn,kind=sf_rl", help="comma-separated AgentConfig overrides joined by '+'")
    p.add_argument("--window", type=int, default=20000)
    p.add_argument("--eval-every", type=int, default=10000)
    p.add_argument("--seed", type=int, default=0, help="the PRNGKey that stage.init draws every seed from")
    p.add_argument("--pose-horizon", type=int, default=None,
                   help="steps of q_diagnose's greedy rollouts from every pose (default: the step limit; 0: none)")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    if a.map not in sfjax.registered():
        raise SystemExit(f"--map {a.map!r}: not a registered map; choose one of {', '.join(sfjax.registered())}")
    variants = [(v, parse_variant(v)) for v in a.variants.split(",")]  # bad variants fail before any compile
    env_over = dict(kv.split("=", 1) for kv in a.env.split("+")) if a.env else {}
    env_over = {k: float(v) for k, v in env_over.items()}  # the reward and noise keys are floats
    env = sfjax.make_env(a.map, image_size=a.image_size, obs="rgb", image_bank=a.image_bank, **env_over)
    opt = astar.mean_optimal_steps(env.layout)
    run = RunConfig(num_envs=a.num_envs, chunk_steps=2048, num_seeds=a.seeds, eval_envs=64, eval_steps=5000)
    out = dict(command=" ".join(sys.argv), map=a.map, image_bank=a.image_bank, image_size=a.image_size, env=env_over,
               astar_reward=float(opt.reward_mean), agent=AGENT, steps=a.steps, results={})
    for name, over in variants:
        print(f"{name}:", flush=True)
        res = run_variant(env, over, run, a.steps, a.window, a.eval_every, a.seed, a.pose_horizon)
        out["results"][name] = res
        print(f"{name}: final test successes {res['successes']} of 50, reward {res['reward_mean']} "
              f"(A* {opt.reward_mean:.3f}); {res['seconds']} s", flush=True)
        for k, v in res["arrivals"].items():
            print(f"  training arrivals {k}: {v}", flush=True)
        for i, d in enumerate(res["diagnosis"]):
            print(f"  seed {i}: " + ", ".join(f"{k} {v}" for k, v in d.items()), flush=True)
        for i, d in enumerate(res["poses"]):
            print(f"  seed {i} at every pose: " + ", ".join(f"{k} {v}" for k, v in d.items()), flush=True)
        if a.out:  # after every variant: a cut-off run keeps what it finished
            pathlib.Path(a.out).parent.mkdir(parents=True, exist_ok=True)
            with open(a.out, "w") as f:
                json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
