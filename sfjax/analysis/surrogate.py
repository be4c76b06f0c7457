"""SF-RL against DQN on a paper map with lattice dynamics and small frames, on the CPU.

    JAX_PLATFORMS=cpu python -m sfjax.analysis.surrogate --map map4 --steps 150000 --seeds 4 \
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
  than the paper's (``AGENT['lr']``); ``--net paper`` is the paper's network (NetworkConfig's
  defaults: bf16 compute, for the GPU) at the paper's 2.5e-5, with ``--image-size 64`` the GPU
  runs' setting, so a refit (below) can run where the published runs did;
* the schedule is the GPU runs' (``AGENT``): learning from 30,000 env steps, ε from 1.0 to 0.1 over
  100,000 more, one batch of 64 per 4 env steps, a replay of 100,000, the target copied every
  1,000 updates, γ = 0.99. Only the envs are fewer (16 a seed, the GPU runs 80).

Per variant (AgentConfig overrides joined by '+'), seeds vmapped in one program, it prints and
writes: the training episodes that ended at the goal per window of env steps, the periodic greedy
test's success rate (``--eval-every``), the final test (50 starts from run.test_seed),
sfjax.analysis.q_table's table at every lattice pose (``poses``), and for SF-RL its reward model
on the goal arrivals it retains (``diagnosis``, as sfjax.analysis.goal_options's).

``--refit-psi N`` (SF-RL) then asks whether ψ or φ is what fails: it freezes the trained θ_φ
and ω, trains ψ alone for N more Eq. 6 updates on the final replay (the run's batch, goal
transitions, lr and target period; a fresh Adam state), and reports the pose table and the
final test again under ``refit``. If Q then has a slope towards the goal, φ holds what ψ needs
and ψ only failed to track it while φ moved; if it stays flat, either φ lacks it or Eq. 6's
vector regression cannot bring it out. ``--refit-loss q`` refits ψ on DQN's scalar loss on
ψᵀω instead (into θ_ψ alone, φ and ω frozen as before), which tells those two apart. On a DQN
run ``--refit-psi N --refit-loss q`` refits its linear Q head the same way, on its frozen φ: the
positive control. ``--refit-fresh`` starts the head (ψ, or DQN's Q) from a new initialisation
instead of the trained one, so a slope it shows was found by the refit, not kept from training.

``--refit-loss sf`` on a DQN run asks the converse: can SF-RL's own heads read the slope out of
features that hold it? With DQN's trained θ_φ frozen (its encoder, ReLU on the units as DQN has
it), a new ω is fitted by Eq. 7's reward term and a new ψ by Eq. 6 (``sf_on_dqn_phi``), from a new
initialisation, on DQN's final replay with both goal options (``--refit-goal N``: N goal arrivals
in every D_R batch and N goal transitions in every D_T batch, as the SF-RL runs of the CPU
table; 0: uniform draws). The DQN run then keeps the arrival frames an SF-RL run keeps
(``Stage.keep_next_frames``), which changes nothing it learns from, but its auto-reset draws
differ, so its own numbers are those of another draw than a run without ``sf``.
"""

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import sfjax
from sfjax.agent import losses as L, replay as replay_lib, trainer, update as U
from sfjax.agent.config import SF_RL_PAPER, AgentConfig, NetworkConfig, RunConfig
from sfjax.mazes import astar, rollout

from sfjax.analysis.goal_options import NET  # the tests' tiny network
from sfjax.analysis.goal_options import diagnose as reward_model_at_goal
from sfjax.analysis.q_table import PoseDiagnosis

AGENT = dict(
    lr=2.5e-4,
    batch_size=64,
    gamma=0.99,
    target_update_every=1000,
    update_every=4,
    learning_starts=30000,
    replay_capacity=100000,
    eps_decay_steps=100000,
    eps_end=0.1,
    max_tasks=1,
)
# The published CPU runs of this script are SF-RL in the paper's form; variants may set the
# learning form's keys back (e.g. kind=sf_rl+sf_target=full+phi_norm=l2+sf_q_weight=10+recon_weight=0.1).
AGENT.update(SF_RL_PAPER)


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


def _adam_fit(loss_of, draw, head0, tgt0, copy, updates: int, key, lr: float, period: int):
    """``updates`` plain-Adam steps of ``head`` on ``loss_of(head, tgt, *draw(k))`` -> (loss, aux),
    a key a step; the target ``tgt`` takes ``copy(head)`` every ``period`` steps (as a run's target
    copy). Returns (the head, the aux of every step)."""
    tx = optax.adam(lr)

    def body(carry, k):
        head, tgt, opt, i = carry
        (_, aux), g = jax.value_and_grad(loss_of, has_aux=True)(head, tgt, *draw(k))
        upd, opt = tx.update(g, opt, head)
        head = optax.apply_updates(head, upd)
        i = i + 1
        tgt = jax.tree_util.tree_map(lambda t, o: jnp.where(i % period == 0, o, t), tgt, copy(head))
        return (head, tgt, opt, i), aux

    (head, _, _, _), aux = jax.lax.scan(body, (head0, tgt0, tx.init(head0), 0), jax.random.split(key, updates))
    return head, aux


def _over_seeds(stage, one, ts):
    """``one(ts_i, key)`` for every seed of ``ts`` (vmapped where the stage has several), jitted,
    each seed with its own key from PRNGKey(7)."""
    keys = jax.random.split(jax.random.PRNGKey(7), stage.num_seeds)
    f = jax.jit(jax.vmap(one) if stage.num_seeds > 1 else one)
    return f(ts, keys if stage.num_seeds > 1 else keys[0])


def refit_psi(stage, ts, updates: int, loss_kind: str = "sf", fresh: bool = False):
    """The value head after ``updates`` more steps with θ_φ, ω and the replay frozen (every seed,
    vmapped): SF-RL's θ_ψ by Eq. 6 (``loss_kind="sf"``: the run's ``SFLearner._sf_loss``, goal
    transitions included) or by DQN's loss on Q = ψᵀω (``"q"``: the true r_t, target ψ⁻ᵀω, Huber,
    still into θ_ψ alone: whether a value with a slope can be read from this φ through ψ's layers
    at all); a DQN run's linear Q head by its own loss (``"q"``, the positive control: DQN's φ
    holds the slope). The run's batch size, learning rate, γ and target period, a fresh Adam
    state (no clipping). ``fresh``: the head starts from a new initialisation (key 11), not from
    the trained one. Returns (params with the new head, the mean loss over the first and the
    last 1,000 steps)."""
    learner, agent = stage.learner, stage.agent
    sf = agent.kind == "sf_rl"
    if not sf and loss_kind != "q":
        raise ValueError(f"a {agent.kind} run's head refits by its own loss only (--refit-loss q), not {loss_kind!r}")
    name = "psi" if sf else "q"

    def one(ts_i, key):
        params = ts_i.params

        def value_loss(head, tgt, batch):
            if not sf:  # DQN's own update loss, gradient into the linear head alone
                hp = {**ts_i.hp, "gamma": agent.gamma}
                return learner._loss({**params, "q": head}, {**params, "q": tgt}, batch, hp)[0]
            if loss_kind == "q":  # DQN's loss on ψᵀω (agent.sf_q_weight's term), here into θ_ψ alone
                phi = jax.lax.stop_gradient(learner._phi(params, jnp.concatenate([batch.obs, batch.next_obs], 0)))
                phi_s, phi_s2 = jnp.split(phi, 2)
                return learner._q_loss(head, params, tgt, batch, agent.gamma, phi_s, phi_s2)
            return learner._sf_loss(head, params, tgt, ts_i.memory, batch, agent.gamma)

        def loss_of(head, tgt, batch):
            loss = value_loss(head, tgt, batch)
            return loss, loss

        def draw(k):
            batch = replay_lib.sample(ts_i.replay, k, agent.batch_size)
            if sf:
                batch = learner.with_goal_transitions(ts_i, U.with_arrival(batch, ts_i.next_frames), k)
            return (batch,)

        if fresh:
            head0 = learner.init_params(jax.random.PRNGKey(11), ts_i.env_state.obs[:1])[name]
            tgt0 = head0
        else:
            head0 = params[name]
            tgt0 = ts_i.target_params if sf else ts_i.target_params["q"]
        tgt0 = jax.tree_util.tree_map(lambda t, h: t.astype(h.dtype), tgt0, head0)
        head, losses = _adam_fit(
            loss_of, draw, head0, tgt0, lambda h: h, updates, key, agent.lr, agent.target_update_every
        )
        return {**params, name: head}, losses

    params, losses = _over_seeds(stage, one, ts)
    losses = np.atleast_2d(np.asarray(losses))
    n = min(1000, losses.shape[1])
    return params, dict(
        first=[round(float(x), 3) for x in losses[:, :n].mean(1)],
        last=[round(float(x), 3) for x in losses[:, -n:].mean(1)],
    )


def sf_on_dqn_phi(stage, ts, updates: int, net, goal: int = 16):
    """SF-RL's heads on a trained DQN's frozen features (every seed, vmapped): an ``SFNetwork``
    whose encoder is DQN's (its θ_φ, ReLU on the units), ω by Eq. 7's reward term on the arrival
    states (D_R: the batch's (s_{t+1}, r_t) and ``goal`` goal arrivals) and ψ by Eq. 6
    (``SFLearner._sf_loss``, ``goal`` goal transitions in every batch) in one loss, both from a new
    initialisation (key 11), the decoder unused; the run's batch, lr, γ and target period, plain
    Adam. Returns (the SF model, its params, {'sf_td', 'reward'}: each loss's mean over the first
    and the last 1,000 steps). Eq. 6's loss may grow while ψ grows towards its scale, 1 / (1 - γ)
    times φ's; the reward term is a regression on fixed features and falls."""
    agent = dataclasses.replace(  # the paper's heads: a target copy of ψ alone (the published refits)
        stage.agent,
        kind="sf_rl",
        goal_samples=goal,
        goal_transitions=goal,
        transfer="none",
        fused_update=True,
        **SF_RL_PAPER,
    )
    model = trainer.build_model(agent, net, stage.env).clone(phi_relu=True)
    learner = U.SFLearner(agent, model, 0)
    init = model.init(jax.random.PRNGKey(11), ts.env_state.obs[(0,) * (ts.env_state.obs.ndim - 3)][None])["params"]

    def one(ts_i, key):
        params = {**init, "phi": ts_i.params["phi"]}

        def loss_of(head, tgt, batch, rb):
            p = {**params, **head}
            l_sf = learner._sf_loss(head["psi"], p, tgt, None, batch, agent.gamma)
            phi = jax.lax.stop_gradient(learner._phi(p, rb.obs))
            l_r = U._masked_mean(
                jax.vmap(L.reward_loss, in_axes=(0, 0, None))(rb.reward, phi, head["omega"]["w"]), rb.valid
            )
            return l_sf + l_r, jnp.stack([l_sf, l_r])

        def draw(k):
            batch = replay_lib.sample(ts_i.replay, k, agent.batch_size)
            batch = learner.with_goal_transitions(ts_i, U.with_arrival(batch, ts_i.next_frames), k)
            rb = U.reward_data_of(batch)
            extra = learner.goal_batch(ts_i, k)
            return batch, (rb if extra is None else U.concat_batches(rb, extra))

        head0 = {"psi": params["psi"], "omega": params["omega"]}
        head, parts = _adam_fit(
            loss_of, draw, head0, head0["psi"], lambda h: h["psi"], updates, key, agent.lr, agent.target_update_every
        )
        return {**params, **head}, parts

    params, parts = _over_seeds(stage, one, ts)
    parts = np.asarray(parts).reshape((stage.num_seeds, updates, 2))
    n = min(1000, updates // 2)  # first and last windows apart, so a short refit still shows a trend
    out = {}
    for j, name in enumerate(("sf_td", "reward")):
        out[name] = dict(
            first=[round(float(x), 4) for x in parts[:, :n, j].mean(1)],
            last=[round(float(x), 4) for x in parts[:, -n:, j].mean(1)],
        )
    return model, params, out


def greedy_final_test(model, params, env, run: RunConfig) -> list:
    """The stage's final test (run.final_test_episodes starts from run.test_seed, greedy) of an
    SF model that no stage holds: Q = ψᵀω of head 0. One summary per seed."""

    def one(p):
        policy = lambda state, rng: jnp.argmax(model.apply({"params": p}, state.obs[None], 0, method=model.q)[0])
        return rollout.evaluate(env, policy, jax.random.PRNGKey(run.test_seed), run.final_test_episodes)

    stats = jax.device_get(jax.jit(jax.vmap(one) if run.num_seeds > 1 else one)(params))
    if run.num_seeds == 1:
        return [rollout.EpisodeStats(*stats).summary()]
    return [rollout.EpisodeStats(*(x[s] for x in stats)).summary() for s in range(run.num_seeds)]


def run_variant(
    env,
    over: dict,
    run: RunConfig,
    steps: int,
    window: int,
    eval_every: int,
    seed: int,
    pose_horizon=None,
    refit: int = 0,
    net=NET,
    agent=AGENT,
    refit_loss: str = "sf",
    fresh: bool = False,
    refit_goal: int = 16,
) -> dict:
    t0 = time.time()
    stage = trainer.make_stage(AgentConfig(**{**agent, **over}), net, run, env, 0)
    kinds = refit_loss.split(",") if refit else []
    if stage.agent.kind != "sf_rl":  # DQN: its linear head by its own loss (q), SF-RL's heads on its φ (sf)
        kinds = kinds if stage.agent.kind == "dqn" else []
        if "sf" in kinds:
            stage.keep_next_frames = True  # the goal arrival frames D_R needs (read at trace time)
    ts = stage.init(jax.random.PRNGKey(seed))
    arrivals, curve, next_eval, grads = {}, [], eval_every, {}
    grad_keys = [k for k in stage.learner.loss_keys if k.endswith(("_grad_norm", "_clipped"))]
    while stage.env_steps(ts) < steps:
        ts, met = stage.run_chunk(ts)
        now = stage.env_steps(ts)
        w = (now - 1) // window
        n, sr = np.atleast_1d(met["episodes"]), np.atleast_1d(met["success_rate"])
        got = np.where(n > 0, np.round(n * np.nan_to_num(sr)), 0).astype(int)
        arrivals[w] = arrivals.get(w, 0) + got
        u = np.atleast_1d(met["chunk_updates"]).astype(float)
        if u.sum():  # each clipped step's gradient norm and clip share, update-weighted over the window
            g = grads.setdefault(w, {"updates": 0.0})
            g["updates"] += u
            for k in grad_keys:
                g[k] = g.get(k, 0.0) + u * np.nan_to_num(np.atleast_1d(met[k]))
        if now >= next_eval:
            ev = stage.evaluate(ts, jax.random.PRNGKey(10_000 + now), 0)
            curve.append(
                dict(
                    env_steps=now,
                    success_rate=[round(float(x), 3) for x in np.atleast_1d(ev["success_rate"])],
                    reward_mean=[round(float(x), 3) for x in np.atleast_1d(ev["reward_mean"])],
                )
            )
            print(f"  {now}: test success {curve[-1]['success_rate']}, {time.time() - t0:.0f} s", flush=True)
            next_eval += eval_every
    rows = stage.final_test(ts, 0)
    rows = rows if isinstance(rows, list) else [rows]
    one = (lambda i: ts.params) if run.num_seeds == 1 else (lambda i: jax.tree_util.tree_map(lambda x: x[i], ts.params))
    table = PoseDiagnosis(env, stage.learner.model, stage.agent.gamma, horizon=pose_horizon)
    poses = [table(one(i)) for i in range(run.num_seeds)]
    # SF-RL: R̂ = φᵀω on the retained goal arrivals (target +1) and on other arrival states
    diag = (
        [reward_model_at_goal(stage, ts, env, i) for i in range(run.num_seeds)] if stage.agent.kind == "sf_rl" else []
    )
    out = {}
    for loss_kind in kinds:
        t1 = time.time()
        if stage.agent.kind == "dqn" and loss_kind == "sf":  # SF-RL's ω and ψ, new, on DQN's frozen φ
            model, params, losses = sf_on_dqn_phi(stage, ts, refit, net, refit_goal)
            rows2 = greedy_final_test(model, params, stage.env, run)
            table2 = PoseDiagnosis(env, model, stage.agent.gamma, horizon=pose_horizon)
            new_head, extra = True, dict(goal=refit_goal)
        else:
            params, losses = refit_psi(stage, ts, refit, loss_kind, fresh)
            rows2 = stage.final_test(ts.replace(params=params), 0)
            rows2 = rows2 if isinstance(rows2, list) else [rows2]
            table2, new_head, extra = table, fresh, {}
        pick = (lambda i: params) if run.num_seeds == 1 else (lambda i: jax.tree_util.tree_map(lambda x: x[i], params))
        out["refit" if loss_kind == "sf" else f"refit_{loss_kind}"] = dict(
            updates=refit,
            loss=loss_kind,
            fresh=new_head,
            loss_values=losses,
            successes=[int(r["successes"]) for r in rows2],
            reward_mean=[round(float(r["reward_mean"]), 3) for r in rows2],
            poses=[table2(pick(i)) for i in range(run.num_seeds)],
            seconds=round(time.time() - t1, 1),
            **extra,
        )
    return dict(
        successes=[int(r["successes"]) for r in rows],
        reward_mean=[round(float(r["reward_mean"]), 3) for r in rows],
        curve=curve,
        poses=poses,
        diagnosis=diag,
        **out,
        arrivals={f"{w * window}-{(w + 1) * window}": [int(x) for x in v] for w, v in sorted(arrivals.items())},
        # agent.grad_clip: per window, each step's mean gradient norm before the clip and the share clipped
        grad_clip={
            f"{w * window}-{(w + 1) * window}": {
                k: [round(float(x), 4) for x in g[k] / np.maximum(g["updates"], 1)] for k in grad_keys
            }
            for w, g in sorted(grads.items())
        },
        seconds=round(time.time() - t0, 1),
    )


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", default="map4", help=f"one of {', '.join(sfjax.registered())}")
    p.add_argument(
        "--image-bank",
        type=int,
        default=4,
        help="views per (cell, heading); 0: the live MJX env (its physics, collisions seen in the frames)",
    )
    p.add_argument("--image-size", type=int, default=16)
    p.add_argument("--obs", default="rgb", help="the env's obs: rgb (default) or gray (the GPU runs' default)")
    p.add_argument("--env", default="", help="EnvConfig overrides joined by '+', e.g. collision_reward=0.0")
    p.add_argument("--steps", type=int, default=150000)
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument(
        "--variants", default="kind=dqn,kind=sf_rl", help="comma-separated AgentConfig overrides joined by '+'"
    )
    p.add_argument("--window", type=int, default=20000)
    p.add_argument("--eval-every", type=int, default=10000)
    p.add_argument("--seed", type=int, default=0, help="the PRNGKey that stage.init draws every seed from")
    p.add_argument(
        "--pose-horizon",
        type=int,
        default=None,
        help="steps of q_diagnose's greedy rollouts from every pose (default: the step limit; 0: none)",
    )
    p.add_argument(
        "--refit-psi",
        type=int,
        default=0,
        help="after training, this many updates of a value head with θ_φ and the replay frozen "
        "(which head and loss: --refit-loss)",
    )
    p.add_argument(
        "--refit-loss",
        default="sf",
        help="the refit's loss: sf (Eq. 6; a DQN run: SF-RL's ω and ψ, new, on its frozen φ), q (DQN's loss "
        "on ψᵀω, into θ_ψ alone; a DQN run: its linear head) or sf,q (both, each from the trained "
        "state; results 'refit' and 'refit_q')",
    )
    p.add_argument(
        "--refit-goal",
        type=int,
        default=16,
        help="a DQN run's sf refit: goal arrivals in every D_R and goal transitions in every D_T batch (0: uniform)",
    )
    p.add_argument(
        "--refit-fresh",
        action="store_true",
        help="the refit starts the head (SF-RL's ψ, DQN's linear Q) from a new initialisation",
    )
    p.add_argument(
        "--net",
        choices=("tiny", "paper"),
        default="tiny",
        help="tiny: the tests' network at lr 2.5e-4 (CPU); paper: NetworkConfig() at the paper's 2.5e-5 (GPU)",
    )
    p.add_argument("--out", default=None)
    a = p.parse_args()
    if a.map not in sfjax.registered():
        raise SystemExit(f"--map {a.map!r}: not a registered map; choose one of {', '.join(sfjax.registered())}")
    bad = set(a.refit_loss.split(",")) - {"sf", "q"}
    if bad:
        raise SystemExit(f"--refit-loss {a.refit_loss!r}: {', '.join(sorted(bad))} not one of sf, q")
    variants = [(v, parse_variant(v)) for v in a.variants.split(",")]  # bad variants fail before any compile
    env_over = dict(kv.split("=", 1) for kv in a.env.split("+")) if a.env else {}
    env_over = {k: float(v) for k, v in env_over.items()}  # the reward and noise keys are floats
    env = sfjax.make_env(a.map, image_size=a.image_size, obs=a.obs, image_bank=a.image_bank, **env_over)
    opt = astar.mean_optimal_steps(env.layout)
    net, agent = (NET, AGENT) if a.net == "tiny" else (NetworkConfig(), {**AGENT, "lr": 2.5e-5})
    run = RunConfig(num_envs=a.num_envs, chunk_steps=2048, num_seeds=a.seeds, eval_envs=64, eval_steps=5000)
    out = dict(
        command=" ".join(sys.argv),
        map=a.map,
        image_bank=a.image_bank,
        image_size=a.image_size,
        env=env_over,
        astar_reward=float(opt.reward_mean),
        agent=agent,
        net=a.net,
        steps=a.steps,
        results={},
    )
    for name, over in variants:
        print(f"{name}:", flush=True)
        res = run_variant(
            env,
            over,
            run,
            a.steps,
            a.window,
            a.eval_every,
            a.seed,
            a.pose_horizon,
            a.refit_psi,
            net,
            agent,
            a.refit_loss,
            a.refit_fresh,
            a.refit_goal,
        )
        out["results"][name] = res
        print(
            f"{name}: final test successes {res['successes']} of 50, reward {res['reward_mean']} "
            f"(A* {opt.reward_mean:.3f}); {res['seconds']} s",
            flush=True,
        )
        for k, v in res["arrivals"].items():
            print(f"  training arrivals {k}: {v}", flush=True)
        for k, v in res["grad_clip"].items():
            print(f"  gradient before the clip {k}: " + ", ".join(f"{a} {b}" for a, b in v.items()), flush=True)
        for i, d in enumerate(res["diagnosis"]):
            print(f"  seed {i}: " + ", ".join(f"{k} {v}" for k, v in d.items()), flush=True)
        for i, d in enumerate(res["poses"]):
            print(f"  seed {i} at every pose: " + ", ".join(f"{k} {v}" for k, v in d.items()), flush=True)
        for key in ("refit", "refit_q"):
            if key not in res:
                continue
            r = res[key]
            print(
                f"  {key}: the head after {r['updates']} updates of {r['loss']} ({r['seconds']} s): loss {r['loss_values']}, "
                f"final test {r['successes']} of 50, reward {r['reward_mean']}",
                flush=True,
            )
            for i, d in enumerate(r["poses"]):
                print(f"  {key} seed {i} at every pose: " + ", ".join(f"{k} {v}" for k, v in d.items()), flush=True)
        if a.out:  # after every variant: a cut-off run keeps what it finished
            pathlib.Path(a.out).parent.mkdir(parents=True, exist_ok=True)
            with open(a.out, "w") as f:
                json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
