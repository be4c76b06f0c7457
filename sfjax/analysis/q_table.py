"""A trained run's values against the true model's, at every lattice pose of its map.

    python -m sfjax.analysis.q_table RUN_DIR [--stage K] [--out FILE.json]

This script asks why a greedy policy stands still where the goal is worth going to.

It takes the latest checkpoint of stage K (default: the latest stage) and every seed of the run.
The observation is the one an episode starts with, or that standing keeps: the 4 stacked frames
of one pose, a "stationary" state. It is rendered at every reachable non-goal cell and heading,
at the cell's centre without noise. Each is compared with the true lattice model
(`sfjax.mazes.astar`), under the run's γ and rewards:
- V*(s) is the optimal return: -0.04 per step and +1 on the arrival, discounted by γ.
- Q*(s, a) is r(s, a) + γ V*(s').
- Standing for ever is worth -0.04 / (1 - γ).

Per seed it reports:
- `greedy_share`: the greedy actions' shares (stand, left, right, forward).
- `greedy_optimal`: the share of poses where the greedy action is one of Q*'s best.
- `regret`: the mean of V*(s) - Q*(s, greedy).
- `q_bias` and `q_rms`: max_a Q(s, a) - V*(s), mean and RMS.
- `by_steps_to_goal`: per band of optimal steps to the goal (1, 2-3, 4-7, 8+), the poses, the
  share whose greedy action is optimal, and the mean max Q against the mean V*: whether Q knows
  the goal where it is near.
- `phi_probe_r2`: the held-out R² of a ridge readout of V* and of the steps to the goal from φ
  (SF-RL's φ; DQN's last hidden layer), half of the cells fitted, the other half scored.
- For SF-RL, the reward model R̂ = φᵀω on these states (the truth is -0.04), with:
  - `false_goal_share`: where R̂(s) > (1 - γ) V*(s). There, standing for ever on R̂ is worth more
    than the way to the goal. This is the trap of RESULTS' candidate (c).
  - `stand_greedy_false_goal_share`: the same share among the poses where standing is greedy.
  - `q_stand_fixed_point_rms`: the RMS of Q(s, stand) - R̂(s) / (1 - γ) where standing is greedy.
    This is near 0 when ψ(s, stand) has reached its self-loop's fixed point.

With `--horizon T` (default: the map's step limit; 0 skips it), the greedy policy also runs
from every such pose in the real env (noisy physics, T steps, stopping at the goal). It sums:
- G, the discounted true return of the rollout;
- Ĝ = Σ γᵗ R̂(s_t+1), the same sum on the reward model (SF-RL).
Then Q(s0, a0) - G splits into two parts:
- `psi_error` = Q - Ĝ, where ψ is not the successor feature of its own greedy policy;
- `reward_model_error` = Ĝ - G, where φᵀω is off along the way.
Each part is given as its mean and RMS over the poses. One rollout per pose is one noisy
sample of the expectation Q stands for, so the means say more than the RMS.

DQN runs get the same table without R̂. Loading uses `sfjax.pose.load_run` (params alone), and
the env is the run's own map and settings.

    python -m sfjax.analysis.q_table RUN_DIR --horizon 0        # the stationary states only (fast on a CPU)
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np


def true_values(lay, gamma: float, step_reward: float, goal_reward: float, collision_reward: float):
    """V* [H, W, 4] and Q* [H, W, 4, A] of the lattice model (deterministic, no noise)."""
    from sfjax.mazes import astar

    n = astar.bfs_cost_to_go(lay).astype(np.float64)
    reach = n < astar.UNREACHABLE
    # n steps to the goal: n - 1 steps of step_reward, then goal_reward on the arrival
    v = np.where(reach, step_reward * (1 - gamma ** (n - 1)) / (1 - gamma) + gamma ** (n - 1) * goal_reward, -np.inf)
    v[tuple(lay.goal)] = 0.0
    H, W = lay.blocked.shape
    q = np.full((H, W, 4, len(astar.ACTIONS)), -np.inf)
    for r in range(H):
        for c in range(W):
            for h in range(4):
                if not reach[r, c, h] or (r, c) == tuple(lay.goal):
                    continue
                for a in astar.ACTIONS:
                    (r2, c2, h2), hit = astar.transition(lay, (r, c, h), a)
                    at_goal = (r2, c2) == tuple(lay.goal)
                    rew = (goal_reward if at_goal else step_reward) + (collision_reward if hit else 0.0)
                    q[r, c, h, a] = rew + (0.0 if at_goal else gamma * v[r2, c2, h2])
    return v, q


def value_probe(x: np.ndarray, y: np.ndarray, groups: np.ndarray, ridge: float = 1e-2, seed: int = 0) -> float:
    """Held-out R² of a ridge readout y ≈ w·x + b: the poses split in two by ``groups`` (a cell's
    four headings on one side), fitted on one half, scored on the other. 1 = x holds y linearly;
    <= 0 = no better than the mean. ``ridge`` is λ per sample on standardised features."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    cells = np.unique(groups)
    held = np.isin(groups, np.random.default_rng(seed).permutation(cells)[: len(cells) // 2])
    xt, yt = x[~held], y[~held]
    mu, sd = xt.mean(0), xt.std(0) + 1e-8
    z = lambda a: (a - mu) / sd
    a = np.c_[z(xt), np.ones(len(xt))]
    reg = ridge * len(xt) * np.eye(a.shape[1])
    reg[-1, -1] = 0.0  # no penalty on the bias
    w = np.linalg.solve(a.T @ a + reg, a.T @ yt)
    pred = np.c_[z(x[held]), np.ones(int(held.sum()))] @ w
    resid, total = ((y[held] - pred) ** 2).sum(), ((y[held] - y[held].mean()) ** 2).sum()
    return float(1.0 - resid / max(total, 1e-12))


def greedy_returns(env, q_and_r_hat, params, poses, horizon: int, gamma: float, key):
    """From every pose, the greedy policy for ``horizon`` steps without auto-reset, stopping at
    the goal or the step limit. Returns (G, Ĝ, Q(s0, a0), reached) per pose."""
    import jax
    import jax.numpy as jnp

    keys = jax.random.split(key, poses.shape[0])
    s0 = jax.vmap(lambda k, p: env.reset(k, pose=p))(keys, poses)
    q0, _ = q_and_r_hat(params, s0.obs)

    def body(carry, t):
        st, alive, g, g_hat = carry
        q, _ = q_and_r_hat(params, st.obs)
        nxt = jax.vmap(env.step)(st, q.argmax(1))
        _, r_hat = q_and_r_hat(params, nxt.obs)
        w = jnp.where(alive, gamma**t, 0.0)
        g, g_hat = g + w * nxt.reward, g_hat + w * r_hat
        return (nxt, alive & ~nxt.done, g, g_hat), nxt.info["success"] & alive

    zero = jnp.zeros(poses.shape[0])
    (_, _, g, g_hat), arrived = jax.lax.scan(
        body, (s0, jnp.ones(poses.shape[0], bool), zero, zero), jnp.arange(horizon, dtype=jnp.float32)
    )
    return g, g_hat, q0.max(1), arrived.any(0)


class PoseDiagnosis:
    """The table above for one env and network: ``PoseDiagnosis(env, model, gamma)(params)`` is
    one seed's dict (params without a seed axis). ``meta`` holds what every seed shares."""

    def __init__(self, env, model, gamma: float, head: int = 0, horizon: int | None = None):
        import jax
        import jax.numpy as jnp

        from sfjax.mazes import image_bank

        lay, cfg = env.layout, env.config
        self.gamma = gamma = float(gamma)
        v_star, q_star = true_values(lay, gamma, cfg.step_reward, cfg.goal_reward, cfg.collision_reward)
        cells = np.argwhere(image_bank.reachable_cells(lay))
        cells = cells[~np.all(cells == np.asarray(lay.goal), axis=1)]
        poses = image_bank.lattice_poses(lay, cells).reshape(-1, 3)
        rc, h = np.repeat(cells, 4, axis=0), np.tile(np.arange(4), len(cells))
        v, qs = v_star[rc[:, 0], rc[:, 1], h], q_star[rc[:, 0], rc[:, 1], h]
        keep = np.isfinite(v)
        self.v, self.q_star = v[keep], qs[keep]
        from sfjax.mazes import astar

        self.steps_to_goal = astar.bfs_cost_to_go(lay)[rc[:, 0], rc[:, 1], h][keep]
        self.cell_id = (rc[:, 0] * lay.blocked.shape[1] + rc[:, 1])[keep]
        poses = jnp.asarray(poses[keep])
        self.obs = jax.jit(jax.vmap(lambda p: env.reset(jax.random.PRNGKey(0), pose=p).obs))(poses)
        self.sf = sf = hasattr(model, "reward")

        def values(params, obs):
            if sf:
                phi = model.apply({"params": params}, obs, method=model.phi)
                r_hat = model.apply({"params": params}, phi, method=model.reward)
                return model.apply({"params": params}, obs, head, method=model.q), r_hat
            return model.apply({"params": params}, obs), jnp.zeros(obs.shape[0])

        self.values = jax.jit(values)
        if sf:  # φ, ψ's input; a DQN / supervised network's φ is params['phi'] (its last hidden layer)
            self.features = jax.jit(lambda params, obs: model.apply({"params": params}, obs, method=model.phi))
        else:
            from sfjax import pose as pose_lib

            enc = pose_lib.feature_fn(model)
            self.features = lambda params, obs: enc(params["phi"], obs)
        self.horizon = env.step_limit if horizon is None else int(horizon)
        self.rollouts = (
            jax.jit(lambda params, key: greedy_returns(env, values, params, poses, self.horizon, gamma, key))
            if self.horizon > 0
            else None
        )
        self.meta = dict(
            gamma=gamma,
            horizon=self.horizon,
            poses=int(len(self.v)),
            v_star_mean=round(float(self.v.mean()), 3),
            stand_forever_value=round(cfg.step_reward / (1 - gamma), 3),
        )

    def __call__(self, params, key=None) -> dict:
        import jax

        gamma, v, qs = self.gamma, self.v, self.q_star
        rnd = lambda x, n=3: round(float(x), n)
        rms = lambda x: rnd(np.sqrt((x**2).mean()))
        q, r_hat = (np.asarray(x, np.float64) for x in self.values(params, self.obs))
        greedy = q.argmax(1)
        q_greedy = qs[np.arange(len(greedy)), greedy]
        qmax = q.max(1)
        out = dict(
            greedy_share=[rnd((greedy == a).mean()) for a in range(q.shape[1])],
            greedy_optimal=rnd((q_greedy >= qs.max(1) - 1e-9).mean()),
            regret=rnd((v - q_greedy).mean()),
            q_bias=rnd((qmax - v).mean()),
            q_rms=rms(qmax - v),
            q_mean_per_action=[rnd(x) for x in q.mean(0)],
        )
        # does Q know the goal where it is near? per band of optimal steps to the goal
        out["by_steps_to_goal"] = {
            f"{lo}-{hi}": dict(
                poses=int(m.sum()),
                greedy_optimal=rnd((q_greedy[m] >= qs[m].max(1) - 1e-9).mean()),
                q_max_mean=rnd(qmax[m].mean()),
                v_star_mean=rnd(v[m].mean()),
            )
            for lo, hi in ((1, 1), (2, 3), (4, 7), (8, 10**6))
            for m in [(self.steps_to_goal >= lo) & (self.steps_to_goal <= hi)]
            if m.any()
        }
        # does φ hold the value / the distance to the goal? a linear readout, held-out cells
        phi = np.asarray(self.features(params, self.obs), np.float64)
        out["phi_probe_r2"] = dict(
            v_star=rnd(value_probe(phi, v, self.cell_id)),
            steps_to_goal=rnd(value_probe(phi, self.steps_to_goal, self.cell_id)),
        )
        if self.sf:
            false_goal, stand = r_hat > (1 - gamma) * v, greedy == 0
            out.update(
                r_hat_mean=rnd(r_hat.mean(), 4),
                r_hat_std=rnd(r_hat.std(), 4),
                r_hat_max=rnd(r_hat.max(), 4),
                false_goal_share=rnd(false_goal.mean()),
                stand_greedy_false_goal_share=rnd(false_goal[stand].mean()) if stand.any() else None,
                q_stand_fixed_point_rms=rms(q[stand, 0] - r_hat[stand] / (1 - gamma)) if stand.any() else None,
            )
        if self.rollouts is not None:
            key = jax.random.PRNGKey(1) if key is None else key
            ret, ret_hat, q0, reached = (np.asarray(x, np.float64) for x in self.rollouts(params, key))
            out.update(
                rollout_reached=rnd(reached.mean()),
                rollout_return_mean=rnd(ret.mean()),
                q0_mean=rnd(q0.mean()),
                q_error_mean=rnd((q0 - ret).mean()),
                q_error_rms=rms(q0 - ret),
            )
            if self.sf:
                out.update(
                    psi_error_mean=rnd((q0 - ret_hat).mean()),
                    psi_error_rms=rms(q0 - ret_hat),
                    reward_model_error_mean=rnd((ret_hat - ret).mean()),
                    reward_model_error_rms=rms(ret_hat - ret),
                )
        return out


def diagnose(run_dir: str, stage: int | None = None, horizon: int | None = None) -> dict:
    """Every seed of stage ``stage`` (default: the latest) of the run in ``run_dir``."""
    from sfjax import pose as pose_lib

    first = pose_lib.load_run(run_dir, stage, 0, restore="params")
    setup, k, st = first.setup, first.k, first.stage
    sf = hasattr(st.model, "reward")
    head = int(k) if sf and getattr(st.learner, "uses_slots", False) else 0
    table = PoseDiagnosis(st.env, st.model, setup.agent.gamma, head, horizon)
    seeds = []
    for i in range(setup.run.num_seeds):
        run = first if i == 0 else pose_lib.load_run(run_dir, k, i, restore="params")
        seeds.append(dict(seed=setup.run.seed + i, **table(run.params)))
    return dict(
        run_dir=os.path.abspath(run_dir),
        stage=int(k),
        map=setup.maps[k],
        method=setup.method,
        env_steps=int(first.meta.get("env_steps", 0)),
        checkpoint=first.position,
        **table.meta,
        seeds=seeds,
    )


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--stage", type=int, default=None)
    p.add_argument(
        "--horizon",
        type=int,
        default=None,
        help="greedy rollout steps from every pose (default: the map's step limit; 0: none)",
    )
    p.add_argument("--out", default=None, help="write the JSON here as well")
    a = p.parse_args(argv)
    from sfjax.pose import PoseError

    try:
        res = diagnose(a.run_dir, a.stage, a.horizon)
    except PoseError as e:  # a bad run dir or stage: the message names it and the choices
        print(f"sfjax.analysis.q_table: {e}", file=sys.stderr)
        return 2
    text = json.dumps(res, indent=1)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    sys.exit(main())
