"""One learner update per agent kind, on ONE seed's TrainState (the trainer vmaps over seeds).

Every learner exposes the same small interface, used by ``sfjax.agent.trainer``:

    learner.init_params(rng, obs)          -> params (variables['params'] of its network)
    learner.init_target(params)            -> target params (None for the supervised learner)
    learner.init_opt(params)               -> dict of optax states
    learner.q_act(params, memory, obs)     -> [N, A] values the behaviour policy is greedy on
    learner.q_task(params, memory, obs, task, k, eq=None) -> [N, A] for the periodic / final test of
                                           task (eq: Eq. 8 / 9 for an SF-RL old task)
    learner.update(ts, data=None)          -> (ts, losses: dict of float32 scalars)
    learner.loss_keys                      -> the keys of ``losses``

Optimiser. Adam with global-norm clipping, written as ``chain(clip_by_global_norm(grad_clip),
scale_by_adam())`` followed by ``params += -lr * updates`` with ``lr = ts.hp['lr']``: the
learning rate is a traced float32 leaf of the TrainState, so seeds vmapped into one program can
use different rates. This is what ``optax.inject_hyperparams(optax.adam)`` would give, without
burying the value inside nested ``multi_transform`` / ``chain`` states (where DQN-FixFeature's
frozen-layer mask puts it). Defaults of ``scale_by_adam`` (b1 0.9, b2 0.999, eps 1e-8): the paper
only names ADAM (``sfjax.agent.adam``).

SF-RL (Sec. III, IV). One "update" is two SGD steps on two objectives with their own Adam states,
in this order:
  1. Eq. 6 (stage 0, or from scratch) / Eq. 10 (transfer, over the heads ψ^i, i <= k) w.r.t. θ_ψ
     only, on a batch of replay transitions D_T. φ_s and φ_s' come from the online θ_φ; only θ_ψ
     has a target copy (θ⁻_ψ); a* is greedy on ψ(φ_s', ·; θ⁻_ψ)ᵀω (online head: ``double_dqn``).
  2. Eq. 7 / Eq. 11 w.r.t. θ_φ, θ_d, ω^k (and B^i, i < k, under sf_transfer) on a batch of reward
     data D_R of the current task and, for the B^i term, one batch from each old task's replay
     slot (D^i_R). The Eq. 6 step's new θ_ψ is used, which does not matter: Eq. 7 does not read θ_ψ.
  Reward on arrival (trainer.py says why): D_R = (s_{t+1}, r_t) and the cumulant is φ(s_{t+1})
  (losses' ``cumulant="phi_t"``), so ψ(s, a)ᵀω = E[r_t + γ Q(s_{t+1}, a*)], the usual Q. s_{t+1} is
  rebuilt as s_t's last three frames + the goal frame from ``ts.next_frames`` (``replay.GoalFrames``;
  the trainer writes it there; at a terminal step it is the goal frame that the auto-reset never
  stores), so D_R comes from ``replay.sample`` (transitions, truncated steps excluded).
  Fused (``agent.fused_update``, the default): steps 1 and 2 share one transition batch (D_R is
  its arrival states) and one forward / backward pass (``SFLearner.fused_grads``), then each
  objective takes its own clipped Adam step as above; the gradients equal the two separate
  steps' on that batch. Only the sampling differs: the unfused update draws D_R independently.
  Goal arrivals (``agent.goal_samples`` / ``agent.goal_transitions``, 0 by default): that many
  goal-arrival states joined to D_R / terminal transitions joined to D_T, drawn from the current
  task's retained goal steps (``replay.sample_goal_arrivals`` / ``sample_goal_transitions``), with
  keys folded from the batch's so the uniform draws stay those of an update without them.
  Per-slot masks (``tasks.slot_update_mask``) multiply the updates after Adam: heads i > k (and
  i < k with ``train_old_heads=False``) and B^k, B^{>k} never move.
  transfer 'omega': step 1 is skipped (ψ fixed) and step 2 trains ω^k only (reward regression
  only: the reconstruction term does not depend on ω, so the decoder is not run). 'omega_psi':
  step 1 as Eq. 10, step 2 ω^k only.

DQN (Mnih et al. 2015): Huber TD loss, full target network, the same CNN; DQN-FixFeature freezes
params['phi']['conv_*'] with ``tasks.masked_optimizer``.

Supervised: cross-entropy of softmax(logits) against A* labels, minibatches drawn uniformly with
replacement from the fixed labelled set.

Working copy (``agent.weight_copy``, on by default; only where ``network.dtype`` is not float32).
The fp32 ``ts.params`` are the master weights; every forward pass reads them cast to the compute
dtype. Cast inside the update, each large kernel was read in fp32 and written in bf16 once more per
update, because the GEMM or Pallas kernel that reads it cannot fuse the convert. With the copy,
``ts.compute_params`` holds those casts (every top-level collection but the model's
``fp32_params``, e.g. SF-RL's ω and B, which it multiplies in fp32), written by the optimiser step's
own loop right after the fp32 step (``_finish``); the forward and backward passes read the copy,
and the gradients w.r.t. it are cast back to fp32 before clipping and Adam. ψ⁻ (θ⁻_ψ, DQN's Q⁻) is
kept in the compute dtype too: it is only ever read by forward passes. Values are those of the
cast-inside update: a bf16 copy is exactly what the cast gave, and a weight's gradient is its bf16
cotangent cast to fp32 either way (tests/test_trainer.py, SF-RL in the paper's form). In SF-RL's
learning form some gradients are sums the copy takes in bf16 and the casts inside in fp32 (θ_φ and
θ_ψ are read twice, by Eq. 6 / 7 and by the Q loss); Adam's moments then agree to that rounding
(up to about 1% of an element on the tests' network), the weights to 1% of an update's step. Cost: 2 bytes of memory per weight.
"""

from __future__ import annotations

from typing import Any, Optional

import jax
import jax.numpy as jnp
import optax

from sfjax.agent import losses as L
from sfjax.agent.adam import Adam, apply_updates, make_adam  # noqa: F401 (re-exported)
from sfjax.agent import replay as replay_lib
from sfjax.agent import tasks

PyTree = Any
f32 = jnp.float32

SF_SLOT_TRANSFERS = ("sf_transfer", "omega", "omega_psi")  # stages that add a task slot


def init_key(rng) -> jax.Array:
    """A typed 'rbg' key for parameter init, drawn from a raw threefry key.

    XLA:CPU compiles the many threefry calls of a Flax ``init`` slowly (18 s vs 4 s with 'rbg' for
    the test-sized SF network on the 2-core CPU); the init is still a pure function of ``rng``,
    but not under ``vmap`` (a batched 'rbg' key draws other bits), so seeds given their own keys
    are initialised one after another (``trainer.Stage._init_all``).
    """
    return jax.random.wrap_key_data(jax.random.bits(rng, (4,), jnp.uint32), impl="rbg")


def copy_every(updates, period: int, target: PyTree, online: PyTree, live_rows: Optional[PyTree] = None) -> PyTree:
    """target <- online when ``updates`` (the count after this update) is a multiple of period.
    ``live_rows`` (``tasks.live_slot_rows``): only those leading rows, the rest being equal in both
    (slots not yet begun never move), so the copy reads and writes less."""
    copy = jnp.mod(updates, period) == 0
    if live_rows is None:
        return jax.tree_util.tree_map(lambda t, o: jnp.where(copy, o, t), target, online)

    # The barrier keeps the in-place row update out of the optimiser step's fusion: XLA fused the
    # two, and a multi-output fusion with a dynamic-update-slice gets fresh buffers for its other
    # outputs (θ_ψ, μ, ν), copied back every update (1.0 GB at 16 seeds; scripts/aot_gpu.py of commit df03f4a).
    online = jax.lax.optimization_barrier(online)

    def one(t, o, n):
        if n < 0:
            return jnp.where(copy, o, t)
        return jax.lax.dynamic_update_slice_in_dim(t, jnp.where(copy, o[:n], t[:n]), 0, 0)

    return jax.tree_util.tree_map(one, target, online, live_rows)


def _masked_mean(x, valid):
    v = valid.astype(f32)
    return jnp.sum(x * v) / jnp.maximum(jnp.sum(v), 1.0)


def with_arrival(tr: replay_lib.Transition, goal: replay_lib.GoalFrames) -> replay_lib.Transition:
    """The batch with s_{t+1} as the env rendered it (reward-on-arrival).

    Where step t did not end the episode the replay's next stack already is s_{t+1}; where it ended
    at the goal, s_{t+1} is s_t's last three frames + the goal frame kept in ``goal``
    (``replay.GoalFrames``); a terminal transition whose goal frame was overwritten is made
    invalid. Batches with a leading task axis ([K, B, ...]) are handled too.
    """
    if tr.action.ndim == 2:
        return jax.vmap(lambda t: with_arrival(t, goal))(tr)
    frame, found = replay_lib.goal_lookup(goal, tr.task, tr.time, tr.env)  # [B, H, W, C]
    c = frame.shape[-1]
    arrived = jnp.concatenate([tr.obs[..., c:], frame.astype(tr.obs.dtype)], axis=-1)
    term = tr.terminal.reshape((-1, 1, 1, 1))
    return tr.replace(next_obs=jnp.where(term, arrived, tr.next_obs), valid=tr.valid & (~tr.terminal | found))


def arrival_reward_data(tr: replay_lib.Transition, goal: replay_lib.GoalFrames) -> replay_lib.RewardBatch:
    """(s_{t+1}, r_t) pairs from a transition batch: D_R under reward-on-arrival."""
    return reward_data_of(with_arrival(tr, goal))


def reward_data_of(tr: replay_lib.Transition) -> replay_lib.RewardBatch:
    """(s_{t+1}, r_t) of a batch whose next_obs is already the arrival state (``with_arrival``)."""
    return replay_lib.RewardBatch(
        obs=tr.next_obs, reward=tr.reward, valid=tr.valid, task=tr.task, time=tr.time, env=tr.env
    )


def concat_batches(a: PyTree, b: PyTree) -> PyTree:
    """Two batches of one kind (``RewardBatch`` or ``Transition``) as one, a's entries first."""
    return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y.astype(x.dtype)], axis=0), a, b)


def _as_dtypes(grads: PyTree, like: PyTree) -> PyTree:
    """``grads`` cast leaf by leaf to the dtypes of ``like`` (gradients w.r.t. the working copy ->
    those of the fp32 master weights, before clipping sums their squares)."""
    return jax.tree_util.tree_map(lambda g, p: g.astype(p.dtype), grads, like)


def grad_stats(name: str, grads: PyTree, clip: float) -> dict:
    """``{name}_grad_norm``: the global norm of one objective's gradient before its clip, and
    ``{name}_clipped``: 1.0 where it exceeds ``agent.grad_clip`` (the clip then scales the step
    down; a chunk's mean is the share of its updates clipped). 0 for no clip: never clipped. The
    norm is the clip's own expression (optax's clip_by_global_norm), so XLA computes it once."""
    norm = jnp.sqrt(optax.tree.norm(grads, squared=True))
    return {f"{name}_grad_norm": norm, f"{name}_clipped": (norm > clip).astype(f32) if clip else jnp.zeros((), f32)}


def _adam_of(agent) -> Adam:
    """The learner's optimiser step from ``agent.adam_mu_dtype`` and ``adam_mu_rounding``."""
    return Adam(
        agent.grad_clip,
        mu_dtype=getattr(agent, "adam_mu_dtype", "float32"),
        mu_rounding=getattr(agent, "adam_mu_rounding", "nearest"),
    )


class _WeightCopy:
    """``agent.weight_copy`` for every learner (the module docstring: "Working copy")."""

    def _init_copy(self, agent, model):
        dtype = jnp.dtype(getattr(model, "dtype", f32))
        on = getattr(agent, "weight_copy", False) and dtype != jnp.dtype(f32)
        self.copy_dtype = dtype if on else None
        self.fp32_keys = tuple(getattr(model, "fp32_params", ()))

    def working_copy(self, params) -> Optional[dict]:
        """The collections of ``params`` the network computes with in its compute dtype, cast to it;
        None without a copy."""
        if self.copy_dtype is None:
            return None
        cast = lambda x: x.astype(self.copy_dtype)
        return {key: jax.tree_util.tree_map(cast, sub) for key, sub in params.items() if key not in self.fp32_keys}

    def forward_of(self, params, copy: Optional[dict]):
        """The parameters as forward passes read them: ``params`` with ``copy``'s collections."""
        return params if copy is None else {**params, **copy}

    def forward_params(self, ts):
        return self.forward_of(ts.params, ts.compute_params)

    def kept(self, ts):
        """``ts`` with the working copy, ψ⁻ / Q⁻ and the optimiser's moments as this learner keeps
        them, made from its fp32 weights: for a state restored without the copy, or built for another
        learner (the bench's variants); ψ⁻'s values as they were, in the copy's dtype (what every
        update would have written) or, without a copy, in fp32; μ in ``agent.adam_mu_dtype``."""
        copy = self.working_copy(ts.params)
        as_like = lambda tree, like: jax.tree_util.tree_map(lambda x, t: x.astype(t.dtype), tree, like)
        # the dtypes this learner keeps: its optimiser's, and its target's (a target ω stays fp32)
        opt = as_like(ts.opt_state, jax.eval_shape(self.init_opt, ts.params))
        target = as_like(ts.target_params, jax.eval_shape(self.init_target, ts.params))
        return ts.replace(compute_params=copy, target_params=target, opt_state=opt)


class SFLearner(_WeightCopy):
    """SF-RL / SF-RL-Transfer on an ``SFNetwork(num_tasks=K_max)``."""

    def __init__(self, agent, model, k: int):
        self.agent, self.model, self.k = agent, model, k
        self._init_copy(agent, model)
        self.transfer = agent.transfer if k > 0 else "none"
        self.uses_slots = self.transfer in SF_SLOT_TRANSFERS
        self.train_psi = self.transfer != "omega"
        self.multihead = self.transfer in ("sf_transfer", "omega_psi")
        self.b_term = self.transfer == "sf_transfer"
        if self.transfer in ("omega", "omega_psi"):
            self.feat_keys = ("omega",)
        else:
            self.feat_keys = ("phi", "decoder", "omega") + (("B",) if self.b_term else ())
        self.recon = "decoder" in self.feat_keys
        self.opt = _adam_of(agent)
        self.tx = self.opt.tx
        eq = getattr(agent, "old_task_eq", 0)
        self.eq = eq if eq in (8, 9) else (8 if agent.train_old_heads else 9)
        self.old_head_data = getattr(agent, "old_head_data", "current")
        # goal arrivals added to every D_R batch (agent.goal_samples)
        self.goal_samples = getattr(agent, "goal_samples", 0)
        # ... and to every D_T batch of Eq. 6 / 10 (agent.goal_transitions; current-task batches only)
        self.goal_transitions = getattr(agent, "goal_transitions", 0)
        # One pass for both objectives (see fused_grads); the literal-Eq. 10 data ("own": old heads
        # on their own tasks' batches) and ω-only transfer keep two passes.
        self.fused = agent.fused_update and self.train_psi and not (self.multihead and self.old_head_data == "own")
        # agent.sf_target=full: θ_φ, θ_ψ and ω have one target copy (ts.target_params {'phi', 'psi',
        # 'omega'}); "psi": θ_ψ alone (ts.target_params is params['psi']'s layout)
        self.full_target = getattr(agent, "sf_target", "psi") == "full"
        # agent.sf_q_weight: a DQN loss on ψᵀω into θ_ψ and θ_φ, a term of the fused pass only; a
        # transfer that keeps ψ fixed ('omega') trains ω alone, so it has none
        self.q_weight = float(getattr(agent, "sf_q_weight", 0.0)) if self.train_psi else 0.0
        if self.q_weight and not self.fused:
            raise ValueError(
                "agent.sf_q_weight is a term of the fused update: set agent.fused_update=true, "
                "old_head_data=current, and a transfer that trains ψ"
            )
        keys = (["sf_td"] if self.train_psi else []) + ["reward_loss"]
        keys += (["recon"] if self.recon else []) + (["b_reg"] if self.b_term else [])
        keys += ["sf_q"] if self.q_weight else []
        grads = (["sf"] if self.train_psi else []) + ["feat"]  # the two clipped Adam steps (grad_stats)
        keys += [f"{g}_{x}" for g in grads for x in ("grad_norm", "clipped")]
        self.loss_keys = tuple(keys)

    # ---- construction ---------------------------------------------------------------------
    def init_params(self, rng, obs):
        return self.model.init(init_key(rng), obs)["params"]

    def init_target(self, params):
        return self.target_of(self.forward_of(params, self.working_copy(params)))

    def target_of(self, fwd):
        """The target copy of the forward parameters ``fwd``: ψ alone, or (sf_target=full) φ, ψ, ω."""
        return {key: fwd[key] for key in ("phi", "psi", "omega")} if self.full_target else fwd["psi"]

    def _target_psi(self, target):
        return target["psi"] if self.full_target else target

    def _phi_target(self, params, target, obs):
        """φ⁻(obs), no gradient: the target encoder under sf_target=full, else the online one."""
        p = {**params, "phi": target["phi"]} if self.full_target else params
        return jax.lax.stop_gradient(self._phi(p, obs))

    def _omega_target(self, params, target):
        """ω⁻ [d], the current head's a* scorer: ω's target copy, or the live ω without one."""
        return (target if self.full_target else params)["omega"]["w"]

    def init_opt(self, params):
        opt = {"feat": self.tx.init({key: params[key] for key in self.feat_keys})}
        if self.train_psi:
            opt["sf"] = self.tx.init(params["psi"])
        return opt

    # ---- values -----------------------------------------------------------------------------
    def q_act(self, params, memory, obs):
        """Q^k = ψ^k(φ_s)ᵀω^k of the current stage's head (memory.k)."""
        return tasks.q_current_task(self.model, params, memory, obs)

    def q_task(self, params, memory, obs, task: int, k: int, eq: Optional[int] = None):
        """Test-time values for ``task``: Eq. 8 / 9 (``eq``, default agent.old_task_eq) for an old
        task with a slot, else Q^k."""
        if self.uses_slots and task < k:
            return tasks.q_values_all_tasks(self.model, params, memory, obs, eq=eq or self.eq)[task]
        return self.q_act(params, memory, obs)

    # ---- losses -------------------------------------------------------------------------------
    def _phi(self, params, obs):
        return self.model.apply({"params": params}, obs, method=self.model.phi)

    def _psi(self, params, psi_params, phi, head):
        v = {"params": {**params, "psi": psi_params}}
        if head is None:
            return self.model.apply(v, phi, method=self.model.psi_all)
        return self.model.apply(v, phi, head, method=self.model.psi)

    def _sf_loss(self, psi_p, params, target, memory, batch, gamma, phis=None, phi_t2=None):
        """Eq. 6 / 10 w.r.t. θ_ψ. ``phis``: (φ_s, φ_s') already computed (the fused update), else
        both from ``params``' θ_φ here, without gradient either way. ``target``: ts.target_params;
        under sf_target=full the cumulant and ψ⁻'s input are φ⁻(s') (``phi_t2`` where already
        computed) and the current head's a* is scored by ω⁻."""
        target_psi = self._target_psi(target)
        agent = self.agent
        if self.multihead and self.old_head_data == "own":
            # Literal Eq. 10: head i on its own task's transitions D^i_T. batch fields [K, B, ...].
            K, B = batch.action.shape
            flat = lambda x: x.reshape((K * B,) + x.shape[2:])
            phi = self._phi(params, jnp.concatenate([flat(batch.obs), flat(batch.next_obs)], 0))
            phi = jax.lax.stop_gradient(phi).reshape(2, K, B, -1).swapaxes(1, 2)  # [2, B, K, d]
            phi_s, phi_s2 = phi[0], phi[1]
            if self.full_target:
                phi_t2 = self._phi_target(params, target, flat(batch.next_obs)).reshape(K, B, -1).swapaxes(0, 1)
            else:
                phi_t2 = phi_s2
            psi_on = self._psi(params, psi_p, phi_s, None)  # [B, K, A, d], head i on its own input
            psi_tg = self._psi(params, target_psi, phi_t2, None)
            sel = jax.lax.stop_gradient(self._psi(params, psi_p, phi_s2, None)) if agent.double_dqn else None
            omegas = tasks.all_omegas({"omega": {"w": self._omega_target(params, target)}}, memory)
            mask = tasks.sf_head_mask(memory, only_current=not agent.train_old_heads)
            disc = (gamma * batch.discount).T  # [B, K]

            def one(p_s, a, d, p_s2, on, tg, w, s):
                return L.sf_td_loss(p_s, a, d, p_s2, on, tg, w, s)

            per_head = jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0, 0, 0 if sel is not None else None))
            per = jax.vmap(per_head, in_axes=(0, 0, 0, 0, 0, 0, None, 0 if sel is not None else None))(
                phi_s, batch.action.T, disc, phi_t2, psi_on, psi_tg, omegas, sel
            )  # [B, K]
            w = mask[None, :] * batch.valid.T.astype(f32)
            return jnp.sum(per * w) / B

        if phis is None:
            phi = self._phi(params, jnp.concatenate([batch.obs, batch.next_obs], 0))
            phis = jnp.split(phi, 2)
        phi_s, phi_s2 = (jax.lax.stop_gradient(x) for x in phis)
        if phi_t2 is None:  # φ(s') as the target reads it: the cumulant and ψ⁻'s input
            phi_t2 = self._phi_target(params, target, batch.next_obs) if self.full_target else phi_s2
        omega_sel = self._omega_target(params, target)
        disc = gamma * batch.discount
        if self.multihead:  # Eq. 10 with every head on the current task's samples (footnote)
            psi_on = self._psi(params, psi_p, phi_s, None)  # [B, K, A, d]
            psi_tg = self._psi(params, target_psi, phi_t2, None)
            sel = jax.lax.stop_gradient(self._psi(params, psi_p, phi_s2, None)) if agent.double_dqn else None
            omegas = tasks.all_omegas({"omega": {"w": omega_sel}}, memory)
            mask = tasks.sf_head_mask(memory, only_current=not agent.train_old_heads)

            def one(p_s, a, d, p_s2, on, tg, s):
                return L.sf_transfer_td_loss(p_s, a, d, p_s2, on, tg, omegas, mask, s)
        else:  # Eq. 6 on head k
            # the stage's own slot, static (memory.k == self.k): θ_ψ^k is then a slice and its gradient
            # a pad, where a traced index made it a scatter into every slot (0.8 GB at 16 seeds)
            head = self.k
            psi_on = self._psi(params, psi_p, phi_s, head)  # [B, A, d]
            psi_tg = self._psi(params, target_psi, phi_t2, head)
            sel = jax.lax.stop_gradient(self._psi(params, psi_p, phi_s2, head)) if agent.double_dqn else None

            def one(p_s, a, d, p_s2, on, tg, s):
                return L.sf_td_loss(p_s, a, d, p_s2, on, tg, omega_sel, s)

        # the cumulant (cumulant="phi_t") is the target's φ(s'): pass φ⁻(s') as losses' phi_t
        per = jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0, 0 if sel is not None else None))(
            phi_s, batch.action, disc, phi_t2, psi_on, psi_tg, sel
        )
        return _masked_mean(per, batch.valid)

    def _feat_loss(self, train_p, params, memory, rb, ob, hp, phi=None):
        """Eq. 7 / 11 w.r.t. ``train_p`` (θ_φ, θ_d, ω^k, B). ``phi``: φ(rb.obs) already computed
        from ``train_p`` (the fused update), else computed here."""
        model = self.model
        p = {**params, **train_p}
        v = {"params": p}
        if phi is None:
            phi = model.apply(v, rb.obs, method=model.phi)
        omega = p["omega"]["w"]
        terms = {
            "reward_loss": _masked_mean(jax.vmap(L.reward_loss, in_axes=(0, 0, None))(rb.reward, phi, omega), rb.valid)
        }
        total = terms["reward_loss"]
        if self.recon:
            s_hat = model.apply(v, phi, method=model.decode)
            s = model.apply(v, rb.obs, method=model.recon_target)
            terms["recon"] = _masked_mean(jax.vmap(L.reconstruction_loss)(s, s_hat), rb.valid)
            total = total + hp["recon_weight"] * terms["recon"]
        if self.b_term:
            # Σ_{i<k} E_{D^i_R} ||φ^i_s − B^i φ^k_s||²: one batch per old slot (ob fields [K, B, ...]).
            phi_old, phi_k = tasks.feature_regression_inputs(model, p, memory, ob.obs)  # [B, K, d]
            # a slot takes part if it holds data (any sampled state valid); inside a slot every state is
            # built from that task's own frames, so all B take part (the feature map needs no labels)
            old_mask = memory.mask & jnp.any(ob.valid, axis=1)
            per = jax.vmap(L.feature_regression_loss, in_axes=(0, 0, None, None))(phi_old, phi_k, p["B"]["w"], old_mask)
            terms["b_reg"] = jnp.mean(per)
            total = total + hp["b_weight"] * terms["b_reg"]
        return total, terms

    # ---- the update ---------------------------------------------------------------------------
    def update(self, ts, data=None):
        del data
        agent = self.agent
        rng, k_t, k_r, k_o = jax.random.split(ts.rng, 4)
        params, memory, hp = ts.params, ts.memory, ts.hp
        fwd = self.forward_params(ts)
        opt = dict(ts.opt_state)
        slot_mask = tasks.slot_update_mask(params, memory, agent.train_old_heads)
        live = tasks.live_slot_rows(params, self.k)  # static: the rows stage k can move
        losses = {}
        if self.fused:
            return self._fused_update(ts, rng, k_t, k_o, slot_mask, live)
        if self.train_psi:
            if self.multihead and self.old_head_data == "own":
                batch = replay_lib.sample_all_tasks(ts.replay, k_t, agent.batch_size)
            else:
                batch = replay_lib.sample(ts.replay, k_t, agent.batch_size)
            batch = self.with_goal_transitions(ts, with_arrival(batch, ts.next_frames), k_t)
            loss, g = jax.value_and_grad(self._sf_loss)(fwd["psi"], fwd, ts.target_params, memory, batch, hp["gamma"])
            g = _as_dtypes(g, params["psi"])
            new_psi, opt["sf"] = self.opt.step(g, opt["sf"], params["psi"], hp["lr"], slot_mask["psi"], live["psi"])
            params = {**params, "psi": new_psi}
            losses.update(sf_td=loss, **grad_stats("sf", g, agent.grad_clip))
        B = agent.batch_size
        rb = arrival_reward_data(replay_lib.sample(ts.replay, k_r, B), ts.next_frames)
        goal = self.goal_batch(ts, k_r)
        if goal is not None:
            rb = concat_batches(rb, goal)
        ob = (
            arrival_reward_data(replay_lib.sample_all_tasks(ts.replay, k_o, B), ts.next_frames) if self.b_term else None
        )
        train_p = {key: params[key] for key in self.feat_keys}
        # Eq. 7 / 11 does not read θ_ψ: the copy from before the Eq. 6 step serves
        (_, terms), g = jax.value_and_grad(self._feat_loss, has_aux=True)(
            {key: fwd[key] for key in self.feat_keys}, fwd, memory, rb, ob, hp
        )
        g = _as_dtypes(g, train_p)
        new_p, opt["feat"] = self.opt.step(
            g,
            opt["feat"],
            train_p,
            hp["lr"],
            {key: slot_mask[key] for key in self.feat_keys},
            {key: live[key] for key in self.feat_keys},
        )
        params = {**params, **new_p}
        losses.update(terms, **grad_stats("feat", g, agent.grad_clip))
        return self._finish(ts, params, opt, rng, losses, live)

    def goal_batch(self, ts, key) -> Optional[replay_lib.RewardBatch]:
        """``agent.goal_samples`` goal arrivals of the current task for D_R (None when 0). Its key
        is folded from the batch's, so the other draws stay those of an update without it."""
        if not self.goal_samples:
            return None
        return replay_lib.sample_goal_arrivals(ts.replay, ts.next_frames, jax.random.fold_in(key, 1), self.goal_samples)

    def with_goal_transitions(self, ts, batch, key) -> replay_lib.Transition:
        """``batch`` and ``agent.goal_transitions`` goal-arrival transitions of the current task
        after it (``batch`` itself when 0; under the fused update they join D_R too, as its
        arrival states). A [K, B] batch (old_head_data='own') is refused by config validation."""
        if not self.goal_transitions:
            return batch
        goal = replay_lib.sample_goal_transitions(
            ts.replay, ts.next_frames, jax.random.fold_in(key, 2), self.goal_transitions
        )
        return concat_batches(batch, goal)

    def _finish(self, ts, params, opt, rng, losses, live):
        updates = ts.updates + 1
        copy = self.working_copy(params)
        rows = {key: live[key] for key in ("phi", "psi", "omega")} if self.full_target else live["psi"]
        online = self.target_of(self.forward_of(params, copy))
        target = copy_every(updates, self.agent.target_update_every, ts.target_params, online, rows)
        ts = ts.replace(
            params=params, target_params=target, opt_state=opt, rng=rng, updates=updates, compute_params=copy
        )
        return ts, {key: losses[key].astype(f32) for key in self.loss_keys}

    def fused_grads(self, params, target, memory, batch, ob, hp, goal=None):
        """(Eq. 6 / 10 loss, its gradient w.r.t. θ_ψ, Eq. 7 / 11 terms, their gradient w.r.t. the
        feature parameters) from ONE forward / backward pass on one batch.

        The two objectives share the batch: D_R is its arrival states (s_{t+1}, r_t), plus ``goal``
        (a ``RewardBatch`` of goal arrivals, ``agent.goal_samples``) where given. φ(s_{t+1}) is
        computed once, with gradient for Eq. 7 and stopped for Eq. 6; φ(s_t) once, stopped. The
        gradients are exactly those of the two separate steps on that batch: Eq. 6 reads θ_φ and ω
        only without gradient (``params``, not the differentiated ``train_p``), and Eq. 7 does not
        read θ_ψ (tests/test_trainer.py checks the equality)."""
        train_p = {key: params[key] for key in self.feat_keys}
        rb = reward_data_of(batch)
        if goal is not None:
            rb = concat_batches(rb, goal)
        # φ(s_t): not differentiated (Eq. 6 stops it, Eq. 7 never reads it), except by sf_q_weight's
        # term, which then computes it once inside the pass, with gradient
        phi_s = None if self.q_weight else self._phi(params, batch.obs)
        # φ⁻(s'): the target encoder's, once, without gradient (sf_target=full)
        phi_t2 = self._phi_target(params, target, batch.next_obs) if self.full_target else None

        def total(psi_p, train_p):
            p = {**params, **train_p}
            phi_s2 = self._phi(p, batch.next_obs)
            phi_s_g = self._phi(p, batch.obs) if self.q_weight else phi_s
            l_sf = self._sf_loss(
                psi_p, params, target, memory, batch, hp["gamma"], phis=(phi_s_g, phi_s2), phi_t2=phi_t2
            )
            phi_r = phi_s2 if goal is None else jnp.concatenate([phi_s2, self._phi(p, goal.obs)], axis=0)
            l_feat, terms = self._feat_loss(train_p, params, memory, rb, ob, hp, phi=phi_r)
            out = l_sf + l_feat
            if self.q_weight:
                q = self._q_loss(psi_p, params, target, batch, hp["gamma"], phi_s_g, phi_s2, phi_t2)
                terms = {**terms, "sf_q": q}
                out = out + self.q_weight * terms["sf_q"]
            return out, (l_sf, terms)

        (_, (l_sf, terms)), (g_psi, g_feat) = jax.value_and_grad(total, argnums=(0, 1), has_aux=True)(
            params["psi"], train_p
        )
        return l_sf, g_psi, terms, g_feat

    def _q_loss(self, psi_p, params, target, batch, gamma, phi_s, phi_s2, phi_t2=None):
        """``agent.sf_q_weight``'s term: DQN's loss (``losses.dqn_loss``, the true r_t) on head k's
        Q = ψ(φ_s, a)ᵀω, with φ_s = φ(s_tm1) differentiated and ψ through ``psi_grad_to_phi``, so the
        gradient reaches θ_ψ and θ_φ; ω is ``params``' (no gradient: it stays Eq. 7's reward
        regressor); a* as Eq. 6's (``double_dqn``). The target: ψ⁻(φ⁻(s'), ·)ᵀω⁻ under
        sf_target=full (``phi_t2`` = φ⁻(s')), else ψ⁻(φ(s'), ·)ᵀω with the online φ(s') stopped."""
        _q_batch = jax.vmap(L.q_from_sf, in_axes=(0, None))  # [B, A, d], [d] -> [B, A]
        model, head, agent = self.model, self.k, self.agent
        omega = jax.lax.stop_gradient(params["omega"]["w"])
        psi_on = model.apply({"params": {**params, "psi": psi_p}}, phi_s, head, method=model.psi_grad_to_phi)
        phi_s2 = jax.lax.stop_gradient(phi_s2)
        x_tg = phi_s2 if phi_t2 is None else phi_t2
        q_tg = _q_batch(self._psi(params, self._target_psi(target), x_tg, head), self._omega_target(params, target))
        q_sel = (
            jax.lax.stop_gradient(_q_batch(self._psi(params, psi_p, phi_s2, head), omega)) if agent.double_dqn else None
        )
        q_on = _q_batch(psi_on, omega)
        per = jax.vmap(
            lambda q, a, r, d, t, s: L.dqn_loss(q, a, r, d, t, s, agent.huber_delta),
            in_axes=(0, 0, 0, 0, 0, 0 if q_sel is not None else None),
        )(q_on, batch.action, batch.reward, gamma * batch.discount, q_tg, q_sel)
        return _masked_mean(per, batch.valid)

    def _fused_update(self, ts, rng, k_t, k_o, slot_mask, live):
        """``update`` with ``agent.fused_update``: both SGD steps from one pass (``fused_grads``),
        each with its own clipped Adam state, as the unfused update."""
        params, opt = ts.params, dict(ts.opt_state)
        B = self.agent.batch_size
        batch = self.with_goal_transitions(ts, with_arrival(replay_lib.sample(ts.replay, k_t, B), ts.next_frames), k_t)
        ob = (
            arrival_reward_data(replay_lib.sample_all_tasks(ts.replay, k_o, B), ts.next_frames) if self.b_term else None
        )
        l_sf, g_psi, terms, g_feat = self.fused_grads(
            self.forward_params(ts), ts.target_params, ts.memory, batch, ob, ts.hp, goal=self.goal_batch(ts, k_t)
        )
        train_p = {key: params[key] for key in self.feat_keys}
        g_psi, g_feat = _as_dtypes(g_psi, params["psi"]), _as_dtypes(g_feat, train_p)
        new_psi, opt["sf"] = self.opt.step(g_psi, opt["sf"], params["psi"], ts.hp["lr"], slot_mask["psi"], live["psi"])
        new_p, opt["feat"] = self.opt.step(
            g_feat,
            opt["feat"],
            train_p,
            ts.hp["lr"],
            {key: slot_mask[key] for key in self.feat_keys},
            {key: live[key] for key in self.feat_keys},
        )
        params = {**params, **new_p, "psi": new_psi}
        clip = self.agent.grad_clip
        stats = {**grad_stats("sf", g_psi, clip), **grad_stats("feat", g_feat, clip)}
        return self._finish(ts, params, opt, rng, {"sf_td": l_sf, **terms, **stats}, live)


class DQNLearner(_WeightCopy):
    """DQN / DQN-Finetune / DQN-FixFeature on a ``DQNNetwork``."""

    def __init__(self, agent, model, k: int, abstract_params):
        self.agent, self.model, self.k = agent, model, k
        self._init_copy(agent, model)
        self.transfer = agent.transfer if k > 0 else "none"
        self.opt = _adam_of(agent)
        # DQN-FixFeature's frozen conv layers: optax's masked chain (the one-pass step has no label tree)
        self.tx = (
            tasks.masked_optimizer(self.opt.tx, abstract_params, "fix_features")
            if self.transfer == "fix_features"
            else self.opt.tx
        )
        self.loss_keys = ("dqn", "q_mean", "q_grad_norm", "q_clipped")

    def init_params(self, rng, obs):
        return self.model.init(init_key(rng), obs)["params"]

    def init_target(self, params):
        return self.forward_of(params, self.working_copy(params))

    def init_opt(self, params):
        return {"q": self.tx.init(params)}

    def q_act(self, params, memory, obs):
        return self.model.apply({"params": params}, obs)

    def q_task(self, params, memory, obs, task: int, k: int, eq: Optional[int] = None):
        return self.q_act(params, memory, obs)  # DQN keeps no old-task heads (no Eq. 8 / 9)

    def _loss(self, params, target, batch, hp):
        model, agent = self.model, self.agent
        if agent.double_dqn:
            q_both = model.apply({"params": params}, jnp.concatenate([batch.obs, batch.next_obs], 0))
            q, q_sel = jnp.split(q_both, 2)
            q_sel = jax.lax.stop_gradient(q_sel)
        else:
            q, q_sel = model.apply({"params": params}, batch.obs), None
        q_t = model.apply({"params": target}, batch.next_obs)

        def one(qq, a, r, d, qt, qs):
            return L.dqn_loss(qq, a, r, d, qt, qs, huber_delta=hp["huber_delta"])

        per = jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0 if q_sel is not None else None))(
            q, batch.action, batch.reward, hp["gamma"] * batch.discount, q_t, q_sel
        )
        q_taken = jnp.take_along_axis(q, batch.action[:, None], axis=1)[:, 0]
        return _masked_mean(per, batch.valid), _masked_mean(q_taken, batch.valid)

    def update(self, ts, data=None):
        del data
        rng, k_b = jax.random.split(ts.rng)
        batch = replay_lib.sample(ts.replay, k_b, self.agent.batch_size)
        (loss, q_mean), g = jax.value_and_grad(self._loss, has_aux=True)(
            self.forward_params(ts), ts.target_params, batch, ts.hp
        )
        g = _as_dtypes(g, ts.params)
        if self.transfer == "fix_features":
            u, opt_q = self.tx.update(g, ts.opt_state["q"], ts.params)
            params = apply_updates(ts.params, u, ts.hp["lr"])
        else:
            params, opt_q = self.opt.step(g, ts.opt_state["q"], ts.params, ts.hp["lr"])
        updates = ts.updates + 1
        copy = self.working_copy(params)
        target = copy_every(updates, self.agent.target_update_every, ts.target_params, self.forward_of(params, copy))
        ts = ts.replace(
            params=params, target_params=target, opt_state={"q": opt_q}, rng=rng, updates=updates, compute_params=copy
        )
        trained = g  # the leaves the clip sees: DQN-FixFeature's frozen layers are outside it
        if self.transfer == "fix_features":
            labels = tasks.trainable_labels(g, "fix_features")
            trained = [
                x for x, lab in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(labels)) if lab == "train"
            ]
        stats = grad_stats("q", trained, self.agent.grad_clip)
        return ts, {"dqn": loss.astype(f32), "q_mean": q_mean.astype(f32), **stats}


class SupervisedLearner(_WeightCopy):
    """The A*-imitation baseline on a ``SupervisedNetwork``; ``data`` = (obs [M, ...], labels [M])."""

    def __init__(self, agent, model, k: int):
        self.agent, self.model, self.k = agent, model, k
        self._init_copy(agent, model)
        self.transfer = agent.transfer if k > 0 else "none"
        self.opt = _adam_of(agent)
        self.tx = self.opt.tx
        self.loss_keys = ("ce", "accuracy")

    def init_params(self, rng, obs):
        return self.model.init(init_key(rng), obs)["params"]

    def init_target(self, params):
        return None

    def init_opt(self, params):
        return {"ce": self.tx.init(params)}

    def q_act(self, params, memory, obs):
        return self.model.apply({"params": params}, obs)  # logits: greedy = the most likely action

    def q_task(self, params, memory, obs, task: int, k: int, eq: Optional[int] = None):
        return self.q_act(params, memory, obs)

    def _loss(self, params, obs, labels):
        logits = self.model.apply({"params": params}, obs)
        ce = jnp.mean(jax.vmap(L.supervised_loss)(logits, labels))
        acc = jnp.mean((jnp.argmax(logits, -1) == labels).astype(f32))
        return ce, acc

    def update(self, ts, data):
        obs_all, labels_all = data
        rng, k_b = jax.random.split(ts.rng)
        idx = jax.random.randint(k_b, (self.agent.batch_size,), 0, labels_all.shape[0])
        (ce, acc), g = jax.value_and_grad(self._loss, has_aux=True)(
            self.forward_params(ts), obs_all[idx], labels_all[idx]
        )
        params, opt = self.opt.step(_as_dtypes(g, ts.params), ts.opt_state["ce"], ts.params, ts.hp["lr"])
        ts = ts.replace(
            params=params,
            opt_state={"ce": opt},
            rng=rng,
            updates=ts.updates + 1,
            compute_params=self.working_copy(params),
        )
        return ts, {"ce": ce.astype(f32), "accuracy": acc.astype(f32)}
