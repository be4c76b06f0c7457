"""SF-RL's goal options (agent.goal_samples, agent.goal_transitions) against uniform draws, and
DQN, on a small sparse maze, CPU.

    JAX_PLATFORMS=cpu python -m sfjax.analysis.goal_options --steps 40000 --seeds 4 \
        --variants uniform,goal_samples=8 --window 8000 --seed 0 --out docs/results/cpu_2026-12-24/goal_samples_s0.json

The maze (LAYOUT below: 3 x 5 cells, episodes start in the left column, the goal behind a
wall, A* return 0.627) is reached by a random walk 0.81 times per 1,000 env steps with the
100-step limit (64 auto-reset envs, 600 steps; Map4: about 0.5, Map3 1.1, from the GPU runs'
training episodes, docs/results/gpu_2026-12-24/goal_arrivals.txt): sparse, at a size a 2-core
CPU trains in minutes. The network is the tests' tiny one (16 x 16 RGB frames). Per setting, seeds vmapped in
one program; prints and writes, per setting and seed, the training episodes that ended at the
goal per window of env steps and the final greedy test (50 starts from run.test_seed), and
(``poses``) sfjax.analysis.q_table's table at every lattice pose: greedy actions and Q against
the true model, and for SF-RL R̂'s false goals and Q's error split into ψ's part and R̂'s.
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
from sfjax.agent.config import SF_RL_PAPER, AgentConfig, NetworkConfig, RunConfig
from sfjax.mazes import astar, parse

from sfjax.analysis.q_table import PoseDiagnosis

LAYOUT = """#######
#SS...#
#S.##.#
#..#G.#
#######"""
STEP_LIMIT = 100

NET = NetworkConfig(
    conv_features=(16, 16, 16),
    conv_kernels=(4, 3, 3),
    conv_strides=(2, 1, 1),
    feature_dim=32,
    decoder_features=(32, 16, 16),
    decoder_upsample="resize_conv",
    psi_hidden=64,
    dtype="float32",
)
# Map4's schedule scaled down: ~13 arrivals before learning starts (Map4: ~15 in 30,000 steps),
# ε to 0.1 over as many steps again, and a replay that forgets the random phase's arrivals by
# the end (Map4: 100,000 transitions, 600,000 steps).
AGENT = dict(
    kind="sf_rl",
    lr=1e-3,
    batch_size=16,
    gamma=0.95,
    target_update_every=250,
    update_every=2,
    learning_starts=16000,
    replay_capacity=20000,
    eps_decay_steps=16000,
    eps_end=0.1,
    double_dqn=True,
    max_tasks=1,
)
# The published CPU runs of this script are SF-RL in the paper's form; variants may set the
# learning form's keys back (e.g. kind=sf_rl+sf_target=full+phi_norm=l2+sf_q_weight=10+recon_weight=0.1).
AGENT.update(SF_RL_PAPER)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=40000)
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument(
        "--variants",
        default="uniform,goal_samples=8",
        help="comma-separated; each 'uniform' or AgentConfig overrides joined by '+', e.g. "
        "goal_samples=8+goal_transitions=8 or kind=dqn",
    )
    p.add_argument("--window", type=int, default=4000)
    p.add_argument("--seed", type=int, default=0, help="the PRNGKey that stage.init draws every seed from")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    layout = parse(LAYOUT, name="sparse3x5")
    env = sfjax.make_env(layout, image_size=16, obs="rgb", step_limit=STEP_LIMIT)
    opt = astar.mean_optimal_steps(layout)
    run = RunConfig(num_envs=16, chunk_steps=512, num_seeds=a.seeds)
    out = dict(
        command=" ".join(sys.argv),
        seed=a.seed,
        layout=LAYOUT,
        astar_reward=float(opt.reward_mean),
        agent=AGENT,
        steps=a.steps,
        results={},
    )
    for variant in a.variants.split(","):
        over = {} if variant == "uniform" else dict(kv.split("=") for kv in variant.split("+"))
        over = {k: (v if k == "kind" else int(v)) for k, v in over.items()}
        t0 = time.time()
        stage = trainer.make_stage(AgentConfig(**{**AGENT, **over}), NET, run, env, 0)
        ts = stage.init(jax.random.PRNGKey(a.seed))
        arrivals = {}
        while stage.env_steps(ts) < a.steps:
            ts, met = stage.run_chunk(ts)
            w = (stage.env_steps(ts) - 1) // a.window
            n, sr = np.atleast_1d(met["episodes"]), np.atleast_1d(met["success_rate"])
            got = np.where(n > 0, np.round(n * np.nan_to_num(sr)), 0).astype(int)
            arrivals[w] = arrivals.get(w, 0) + got
        rows = stage.final_test(ts, 0)
        rows = rows if isinstance(rows, list) else [rows]
        succ, rew = [r["successes"] for r in rows], [r["reward_mean"] for r in rows]
        table = PoseDiagnosis(
            env, stage.learner.model, stage.agent.gamma
        )  # sfjax.analysis.q_table's, every lattice pose
        poses = [
            table(ts.params if a.seeds == 1 else jax.tree_util.tree_map(lambda x: x[i], ts.params))
            for i in range(a.seeds)
        ]
        diag = [diagnose(stage, ts, env, i) for i in range(a.seeds)] if stage.agent.kind == "sf_rl" else []
        res = dict(
            successes=[int(s) for s in succ],
            reward_mean=[round(float(r), 3) for r in rew],
            diagnosis=diag,
            poses=poses,
            arrivals={f"{w * a.window}-{(w + 1) * a.window}": [int(x) for x in v] for w, v in sorted(arrivals.items())},
            seconds=round(time.time() - t0, 1),
        )
        out["results"][variant] = res
        print(
            f"{variant}: final test successes {res['successes']} of 50, reward {res['reward_mean']} "
            f"(A* {opt.reward_mean:.3f}); {res['seconds']} s",
            flush=True,
        )
        for k, v in res["arrivals"].items():
            print(f"  training arrivals {k}: {v}", flush=True)
        for i, d in enumerate(diag):
            print(f"  seed {i}: " + ", ".join(f"{k} {v}" for k, v in d.items()), flush=True)
        for i, d in enumerate(poses):
            print(f"  seed {i} at every pose: " + ", ".join(f"{k} {v}" for k, v in d.items()), flush=True)
    if a.out:
        pathlib.Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)


def diagnose(stage, ts, env, i, n=256):
    """Seed i's reward model and greedy choice at the end: R̂ = φᵀω on the retained goal
    arrivals (target +1) and on the other arrival states of a uniform D_R draw (target <= -0.04:
    where R̂ > 0 there, "stand" there collects R̂ / (1 - γ)), and the greedy action at the test
    starts (0 = stand)."""
    from sfjax.agent import replay as replay_lib, update as U

    one = (lambda tree: tree) if stage.num_seeds == 1 else (lambda tree: jax.tree_util.tree_map(lambda x: x[i], tree))
    params, memory, buf, goal = one(ts.params), one(ts.memory), one(ts.replay), one(ts.next_frames)
    model = stage.learner.model
    r_hat = lambda obs: np.asarray(model.apply({"params": params}, obs, method=model.phi) @ params["omega"]["w"])
    g = replay_lib.sample_goal_arrivals(buf, goal, jax.random.PRNGKey(1), n)
    tr = U.with_arrival(replay_lib.sample(buf, jax.random.PRNGKey(2), n), goal)
    other = np.asarray(tr.valid & ~tr.terminal)
    r_other = r_hat(tr.next_obs)[other]
    starts = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(stage.run.test_seed), 50))
    q = np.asarray(stage.learner.q_act(params, memory, starts.obs))
    found = bool(np.asarray(g.valid).any())
    out = dict(
        goal_states=len(set(zip(np.asarray(g.time).tolist(), np.asarray(g.env).tolist()))) if found else 0,
        r_hat_goal=round(float(r_hat(g.obs).mean()), 3) if found else None,
        r_hat_other_mean=round(float(r_other.mean()), 4),
        r_hat_other_max=round(float(r_other.max()), 3),
        r_hat_other_pos=round(float((r_other > 0).mean()), 3),
        start_greedy_stand=round(float((q.argmax(1) == 0).mean()), 2),
        start_q=[round(float(x), 2) for x in q.mean(0)],
    )
    return out


if __name__ == "__main__":
    main()
