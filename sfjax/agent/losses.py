"""The paper's objectives as small pure functions on ONE transition / sample (rlax style).

Callers batch with ``jax.vmap`` (shared arguments such as ω or a task mask get ``in_axes=None``)
and take the mean over the batch, which is the E[...] of each equation. Every function upcasts
its inputs to fp32, so bf16 network outputs are fine.

Time indices follow rlax: a transition is (s_tm1, a_tm1, r_t, discount_t, s_t); discount_t is
γ, or 0 when s_t is terminal (keep γ at a step-limit truncation).

Which state's φ is the cumulant (the SF "reward")? Eq. 6 writes φ_s + γψ(φ_s', a*) with
R(s) ≈ φ_sᵀω. Our env (docs/DESIGN.md) pays the reward of a step on arrival -- +1 on the step that
reaches the goal, -0.96 on a collision -- and the goal step is terminal. With the cumulant
φ_{s_tm1}, the +1 would sit on a state that is never a "s" (its transition is cut by
discount_t = 0), and a collision penalty is not a function of s_tm1 at all (it depends on a_tm1).
So by default the cumulant is φ_{s_t} (the state the reward was received in, whose 4 frames show
the collision or the goal) and D_R pairs (s_t, r_t): ψ(s_tm1, a)ᵀω = E[r_t + γ Q(s_t, a*)], the
usual Q. ``cumulant="phi_tm1"`` gives the literal Eq. 6; it then needs D_R = (s_tm1, r_t). The
trainer uses the default only (docs/DESIGN.md has the measurement against the literal pairing).
"""

from __future__ import annotations

from typing import Optional

import chex
import jax
import jax.numpy as jnp

Array = jax.Array

_f32 = lambda x: jnp.asarray(x, jnp.float32)


def _reduce(x: Array, reduction: str) -> Array:
    if reduction == "sum":
        return jnp.sum(x)
    if reduction == "mean":
        return jnp.mean(x)
    raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")


def q_from_sf(psi: Array, omega: Array) -> Array:
    """Eq. 3: Q(s, a) = ψ(φ_s, a)ᵀω.  psi [A, d], omega [d] -> [A] (fp32)."""
    chex.assert_rank([psi, omega], [2, 1])
    return _f32(psi) @ _f32(omega)


def q_old_task(psi_i: Array, B_i: Optional[Array], omega_i: Array) -> Array:
    """Q^i of an old task i < k from the current features φ^k (Eq. 8 / Eq. 9).

    Eq. 8: Q^i(s, a) = (B^i ψ^i(φ^k_s, a))ᵀ ω^i, with psi_i = ψ^i(φ^k_s, ·) [A, d] -- the head that
           Eq. 10 keeps training on the current features -- and B_i [d, d].
    Eq. 9: Q^i(s, a) = ψ^i(B^i φ^k_s, a)ᵀ ω^i, i.e. the preserved old head evaluated on the mapped
           features; pass psi_i = ψ^i(B^i φ^k_s, ·) and B_i=None (B already applied to the input).
    Returns [A] (fp32).
    """
    chex.assert_rank([psi_i, omega_i], [2, 1])
    psi_i = _f32(psi_i)
    if B_i is not None:
        chex.assert_shape(B_i, (psi_i.shape[-1], psi_i.shape[-1]))
        psi_i = psi_i @ _f32(B_i).T  # row a: B^i ψ^i(·, a)
    return q_from_sf(psi_i, omega_i)


def sf_td_loss(
    phi_tm1: Array,
    a_tm1: Array,
    discount_t: Array,
    phi_t: Array,
    psi_tm1: Array,
    psi_target_t: Array,
    omega: Array,
    psi_select_t: Optional[Array] = None,
    *,
    cumulant: str = "phi_t",
    reduction: str = "sum",
) -> Array:
    """Eq. 6, the successor-feature TD loss for one transition (optimises θ_ψ only).

        L(θ_ψ) = E[(φ_s + γ ψ(φ_s', a*; θ⁻_ψ) − ψ(φ_s, a; θ_ψ))²],  a* = argmax_a' ψ(φ_s', a')ᵀω

    Args:
      phi_tm1: φ(s_tm1) [d].  phi_t: φ(s_t) [d].  (One of them is the cumulant, see module doc.)
      a_tm1: action taken in s_tm1 [].  discount_t: γ, 0 at terminal [].
      psi_tm1: ψ(φ_{s_tm1}, ·; θ_ψ) [A, d] -- the online head; compute it from stop_gradient(φ)
        (``SFNetwork.psi`` does) so that no gradient reaches θ_φ.
      psi_target_t: ψ(φ_{s_t}, ·; θ⁻_ψ) [A, d] -- the target head (only θ_ψ has a target copy in
        the paper; φ_{s_t} comes from the online θ_φ).
      omega: ω [d], only used to pick a*.
      psi_select_t: None (default, the paper: "computed by inserting ψ(φ_s', a*; θ⁻)", so a* is
        greedy w.r.t. the target head, as in DQN), or the online ψ(φ_{s_t}, ·; θ_ψ) [A, d] to pick
        a* double-DQN style (van Hasselt et al. 2016) while still evaluating with θ⁻.
      cumulant: "phi_t" (default) or "phi_tm1" (literal Eq. 6).
      reduction: "sum" (default: the squared norm over the d features, as the paper's (·)² of a
        vector) or "mean" (1/d of it). Eq. 6 is minimised by its own optimiser step, and Adam is
        invariant to a constant loss scale, so this mainly matters for plain SGD.

    Returns: scalar loss. The target (cumulant and ψ⁻ term) is under stop_gradient.
    """
    chex.assert_rank([phi_tm1, a_tm1, discount_t, phi_t, psi_tm1, psi_target_t, omega], [1, 0, 0, 1, 2, 2, 1])
    chex.assert_equal_shape([phi_tm1, phi_t, omega])
    chex.assert_equal_shape([psi_tm1, psi_target_t])
    chex.assert_shape(psi_tm1, (None, phi_tm1.shape[0]))
    if cumulant == "phi_t":
        c = phi_t
    elif cumulant == "phi_tm1":
        c = phi_tm1
    else:
        raise ValueError(f"cumulant must be 'phi_t' or 'phi_tm1', got {cumulant!r}")
    select = psi_target_t if psi_select_t is None else psi_select_t
    chex.assert_equal_shape([select, psi_target_t])
    a_star = jnp.argmax(q_from_sf(select, omega))
    target = _f32(c) + _f32(discount_t) * _f32(psi_target_t)[a_star]
    target = jax.lax.stop_gradient(target)
    td = target - _f32(psi_tm1)[a_tm1]
    return _reduce(jnp.square(td), reduction)


def sf_transfer_td_loss(
    phi_tm1: Array,
    a_tm1: Array,
    discount_t: Array,
    phi_t: Array,
    psi_tm1: Array,
    psi_target_t: Array,
    omegas: Array,
    head_mask: Array,
    psi_select_t: Optional[Array] = None,
    *,
    cumulant: str = "phi_t",
    reduction: str = "sum",
) -> Array:
    """Eq. 10, the SF TD loss of stage k over the heads ψ^1..ψ^k, all on the current features φ^k.

        L^k({θ_ψ^i}) = Σ_{i≤k} E_{D^i_T}[(φ^k_s + γ ψ^i(φ^k_s', a^{i*}; θ⁻_ψ^i) − ψ^i(φ^k_s, a; θ_ψ^i))²]
        a^{i*} = argmax_a' ψ^i(φ^k_s', a')ᵀ ω^i

    Each head gets its own greedy action under its own ω^i. Args as ``sf_td_loss`` with a leading
    task-slot axis K: psi_tm1 / psi_target_t (/ psi_select_t) [K, A, d], omegas [K, d]
    (``tasks.all_omegas``), and head_mask [K] (1 for the heads to train: i ≤ k for the full Eq. 10,
    or one-hot(k) for the paper's footnote variant that trains only ψ^k; ``tasks.sf_head_mask``).
    The paper's footnote also allows evaluating every head on current-task samples; to use D^i_T
    per head, vmap over per-task batches with the matching one-hot masks.

    Returns: scalar, Σ_i head_mask_i · (Eq. 6 term of head i).
    """
    chex.assert_rank([psi_tm1, psi_target_t, omegas, head_mask], [3, 3, 2, 1])
    chex.assert_equal_shape([psi_tm1, psi_target_t])
    chex.assert_shape(omegas, (psi_tm1.shape[0], psi_tm1.shape[-1]))
    chex.assert_shape(head_mask, (psi_tm1.shape[0],))
    one = lambda p, pt, w, ps: sf_td_loss(
        phi_tm1,
        a_tm1,
        discount_t,
        phi_t,
        p,
        pt,
        w,
        ps,
        cumulant=cumulant,
        reduction=reduction,
    )
    if psi_select_t is None:
        per_head = jax.vmap(lambda p, pt, w: one(p, pt, w, None))(psi_tm1, psi_target_t, omegas)
    else:
        per_head = jax.vmap(one)(psi_tm1, psi_target_t, omegas, psi_select_t)
    return jnp.sum(_f32(head_mask) * per_head)


def reward_loss(r: Array, phi: Array, omega: Array) -> Array:
    """First term of Eq. 7: (R(s) − φ_sᵀω)².  r [], phi [d], omega [d] -> scalar."""
    chex.assert_rank([r, phi, omega], [0, 1, 1])
    chex.assert_equal_shape([phi, omega])
    return jnp.square(_f32(r) - _f32(phi) @ _f32(omega))


def reconstruction_loss(s: Array, s_hat: Array, reduction: str = "mean") -> Array:
    """Second term of Eq. 7: (s − d(φ_s))².  s is the *scaled* observation
    (``networks.preprocess_obs`` / ``SFNetwork.recon_target``), s_hat the decoder output [H, W, C].

    reduction "mean" (default) over pixels and channels, or "sum" (the literal squared norm). The
    paper does not say; with "sum" the image term would outweigh the single reward term of the same
    objective by H·W·C (16384 for 64x64x4) in the gradient that reaches the shared φ.
    """
    chex.assert_rank(s, 3)
    chex.assert_equal_shape([s, s_hat])
    return _reduce(jnp.square(_f32(s) - _f32(s_hat)), reduction)


def reward_recon_loss(
    r: Array, phi: Array, omega: Array, s: Array, s_hat: Array, recon_weight: float = 1.0, recon_reduction: str = "mean"
) -> Array:
    """Eq. 7, reward regression plus reconstruction for one sample (θ_φ, θ_d, ω).

        L(θ_φ, θ_d, ω) = E_{(s, R(s)) ∈ D_R}[(R(s) − φ_sᵀω)² + (s − d(φ_s; θ_d))²]

    Args: r [] the reward paired with s (by default r_t with s_t, see module doc), phi = φ(s) [d],
    omega [d], s the scaled observation [H, W, C], s_hat = d(φ_s) [H, W, C]. recon_weight scales the
    second term (1 = the paper); recon_reduction see ``reconstruction_loss``.
    """
    return reward_loss(r, phi, omega) + recon_weight * reconstruction_loss(s, s_hat, recon_reduction)


def feature_regression_loss(phi_old: Array, phi_k: Array, B: Array, old_mask: Array, reduction: str = "mean") -> Array:
    """The B^i term of Eq. 11: Σ_{i<k} (φ^i_s − B^i φ^k_s)², for one sample per old task.

    phi_old [K, d]: φ^i(s^i) from the *frozen* stage-i encoder (a target: stop_gradient here).
    phi_k [K, d]: φ^k(s^i), the current encoder on the same sample s^i ∈ D^i_R (rows may share one
    s). B [K, d, d]. old_mask [K]: 1 for the old tasks i < k (``TaskMemory.mask``), 0 elsewhere
    (the current slot, whose B^k = I, and unused slots). Gradients reach B^i and φ^k: the
    regression both fits the maps and makes φ^k keep representing the old features.
    reduction over the d features: "mean" (default, puts this term on the per-element scale of
    ``reconstruction_loss``'s default, as both share Eq. 11's objective) or "sum".
    """
    chex.assert_rank([phi_old, phi_k, B, old_mask], [2, 2, 3, 1])
    chex.assert_equal_shape([phi_old, phi_k])
    k, d = phi_k.shape
    chex.assert_shape(B, (k, d, d))
    chex.assert_shape(old_mask, (k,))
    pred = jnp.einsum("kij,kj->ki", _f32(B), _f32(phi_k))
    err = jnp.square(jax.lax.stop_gradient(_f32(phi_old)) - pred)
    per_task = jax.vmap(lambda e: _reduce(e, reduction))(err)
    return jnp.sum(_f32(old_mask) * per_task)


def feature_transfer_loss(
    r: Array,
    phi: Array,
    omega: Array,
    s: Array,
    s_hat: Array,
    phi_old: Array,
    phi_k_old: Array,
    B: Array,
    old_mask: Array,
    recon_weight: float = 1.0,
    feature_weight: float = 1.0,
    recon_reduction: str = "mean",
    feature_reduction: str = "mean",
) -> Array:
    """Eq. 11, stage k's objective for (θ_φ, θ_d, ω^k, B^1..B^{k-1}) on one sample.

        L^k = E_{D^k_R}[(R(s) − φ^k_sᵀω^k)² + (s − d(φ^k_s))²] + Σ_{i<k} E_{D^i_R}[(φ^i_s − B^i φ^k_s)²]

    r, phi, omega, s, s_hat: the Eq. 7 sample of the current task (see ``reward_recon_loss``).
    phi_old [K, d], phi_k_old [K, d], B [K, d, d], old_mask [K]: the old-task term, see
    ``feature_regression_loss``. With old_mask all zero (stage 1) this is Eq. 7.
    """
    return reward_recon_loss(
        r, phi, omega, s, s_hat, recon_weight, recon_reduction
    ) + feature_weight * feature_regression_loss(phi_old, phi_k_old, B, old_mask, feature_reduction)


def _huber(x: Array, delta: float) -> Array:
    ax = jnp.abs(x)
    quad = jnp.minimum(ax, delta)
    return 0.5 * jnp.square(quad) + delta * (ax - quad)


def dqn_loss(
    q_tm1: Array,
    a_tm1: Array,
    r_t: Array,
    discount_t: Array,
    q_target_t: Array,
    q_select_t: Optional[Array] = None,
    huber_delta: Optional[float] = 1.0,
) -> Array:
    """DQN loss (Mnih et al. 2015) for one transition.

        δ = r_t + γ_t Q(s_t, a*; θ⁻) − Q(s_tm1, a_tm1; θ),  a* = argmax_a Q(s_t, a; θ⁻)

    q_select_t: None (plain DQN) or the online Q(s_t, ·; θ) [A] for double DQN.
    huber_delta=1.0 (default): Huber loss, which is Mnih et al.'s clipping of the error to [-1, 1];
    None: 0.5 δ² (squared). Returns a scalar; the target is under stop_gradient.
    """
    chex.assert_rank([q_tm1, a_tm1, r_t, discount_t, q_target_t], [1, 0, 0, 0, 1])
    chex.assert_equal_shape([q_tm1, q_target_t])
    select = q_target_t if q_select_t is None else q_select_t
    chex.assert_equal_shape([select, q_target_t])
    a_star = jnp.argmax(select)
    target = jax.lax.stop_gradient(_f32(r_t) + _f32(discount_t) * _f32(q_target_t)[a_star])
    td = target - _f32(q_tm1)[a_tm1]
    if huber_delta is None:
        return 0.5 * jnp.square(td)
    return _huber(td, huber_delta)


def supervised_loss(logits: Array, label: Array) -> Array:
    """Cross-entropy of the softmax over actions against the A* label: −log softmax(logits)[label].

    logits [A], label [] (int). Returns a scalar.
    """
    chex.assert_rank([logits, label], [1, 0])
    return -jax.nn.log_softmax(_f32(logits))[label]
