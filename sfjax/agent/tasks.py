"""Sequential transfer (Sec. IV) as data: a fixed-shape memory of finished tasks and stage helpers.

Stages k = 0, 1, ... (0-based; the paper's task k+1) use one ``SFNetwork(num_tasks=K_max)``.
Task i owns slot i of every stacked parameter: ψ head params['psi'][...][i], map
params['B']['w'][i]. The live params hold the current task's ω^k (params['omega']['w']);
a ``TaskMemory`` holds, for the finished tasks i < k:

  phi    the frozen θ_φ^i snapshot (leaves [K_max, ...]) -- φ^i_s for the Eq. 11 targets;
  psi    the ψ^i head as it was when task i finished (params['psi'] layout, slot i) -- Eq. 9;
  omega  ω^i [K_max, d];
  mask   [K_max] bool, True for finished slots;  k  int32 [], the current stage index.

B^i (i < k) are *not* in the memory: they keep being trained in later stages (Eq. 11), so they
live in params['B']. Every shape is fixed by K_max and stage indices are arrays, so a jitted update
does not retrace when the stage changes.

Lifecycle::

    params = model.init(rng, obs)['params']; memory = new_memory(params)
    ... train stage 0 ...
    memory = push_task(memory, params, 0); params = init_stage_from(params, 1)   # new optimiser state
    ... train stage 1 with Eq. 10 (heads sf_head_mask(memory)) and Eq. 11 (old_mask=memory.mask),
        updates multiplied by slot_update_mask(params, memory) ...

``params`` throughout means ``variables['params']`` of an ``SFNetwork``.
"""

from __future__ import annotations

from typing import Any, Tuple

import flax
import jax
import jax.numpy as jnp
import optax

Array = jax.Array
PyTree = Any


@flax.struct.dataclass
class TaskMemory:
    phi: PyTree
    psi: PyTree
    omega: Array
    mask: Array
    k: Array

    @property
    def max_tasks(self) -> int:
        return self.omega.shape[0]


def _num_slots(params: PyTree) -> int:
    return params["B"]["w"].shape[0]


def new_memory(params: PyTree) -> TaskMemory:
    """An empty memory shaped after ``params`` (K_max = params['B']['w'].shape[0]); k = 0."""
    K = _num_slots(params)
    d = params["omega"]["w"].shape[0]
    stack = lambda x: jnp.zeros((K,) + x.shape, x.dtype)
    return TaskMemory(
        phi=jax.tree_util.tree_map(stack, params["phi"]),
        psi=jax.tree_util.tree_map(jnp.zeros_like, params["psi"]),
        omega=jnp.zeros((K, d), params["omega"]["w"].dtype),
        mask=jnp.zeros((K,), bool),
        k=jnp.zeros((), jnp.int32),
    )


def push_task(memory: TaskMemory, params: PyTree, k) -> TaskMemory:
    """Snapshots finished stage k into slot k (θ_φ^k, head ψ^k, ω^k); memory.k becomes k + 1.

    k may be a traced int. Call before ``init_stage_from(params, k + 1)``.
    """
    k = jnp.asarray(k, jnp.int32)
    phi = jax.tree_util.tree_map(lambda m, p: m.at[k].set(p), memory.phi, params["phi"])
    psi = jax.tree_util.tree_map(lambda m, p: m.at[k].set(p[k]), memory.psi, params["psi"])
    return memory.replace(
        phi=phi, psi=psi, omega=memory.omega.at[k].set(params["omega"]["w"]), mask=memory.mask.at[k].set(True), k=k + 1
    )


def init_stage_from(prev_params: PyTree, k, *, omega: str = "copy", rng=None, copy_psi: bool = True) -> PyTree:
    """Parameters of stage k initialised from stage k-1 (Sec. IV, step 1).

    θ_φ and θ_d are kept; head ψ^k is a copy of ψ^{k-1} (``copy_psi``; otherwise slot k keeps
    whatever it holds, i.e. its random init); B^k = I and so are all later slots. The old maps
    B^i, i < k, are *kept*, not reset: φ^k starts equal to φ^{k-1}, so the map to φ^i learned in
    stage k-1 is still right, while I would be wrong for i < k-1. ω^k: "copy" (default; the reward
    structure is shared between mazes and Eq. 7 re-fits it anyway), "zeros", or "init" (a fresh
    N(0, 1/d) draw, as ``RewardWeights``; needs ``rng``). Start a fresh optimiser state too.
    """
    k = jnp.asarray(k, jnp.int32)
    params = dict(prev_params)
    if copy_psi:
        params["psi"] = jax.tree_util.tree_map(lambda x: x.at[k].set(x[k - 1]), prev_params["psi"])
    w = prev_params["B"]["w"]
    K, d, _ = w.shape
    later = (jnp.arange(K) >= k)[:, None, None]
    params["B"] = {"w": jnp.where(later, jnp.eye(d, dtype=w.dtype), w)}
    w_omega = prev_params["omega"]["w"]
    if omega == "copy":
        pass
    elif omega == "zeros":
        params["omega"] = {"w": jnp.zeros_like(w_omega)}
    elif omega == "init":
        if rng is None:
            raise ValueError("omega='init' needs rng")
        fresh = jax.random.normal(rng, w_omega.shape, w_omega.dtype) * w_omega.shape[0] ** -0.5
        params["omega"] = {"w": fresh}
    else:
        raise ValueError(f"omega must be 'copy', 'zeros' or 'init', got {omega!r}")
    return params


def active_tasks(memory: TaskMemory) -> Array:
    """[K_max] bool: slots i ≤ k (finished tasks plus the current one)."""
    return jnp.arange(memory.max_tasks) <= memory.k


def sf_head_mask(memory: TaskMemory, only_current: bool = False) -> Array:
    """[K_max] float head mask for ``losses.sf_transfer_td_loss``: i ≤ k (Eq. 10), or one-hot(k)
    for the footnote variant that trains only ψ^k and keeps the old heads as preserved networks."""
    idx = jnp.arange(memory.max_tasks)
    m = (idx == memory.k) if only_current else (idx <= memory.k)
    return m.astype(jnp.float32)


def all_omegas(params: PyTree, memory: TaskMemory) -> Array:
    """[K_max, d]: ω^i from the memory for i < k, the live ω^k in slot k (zeros beyond)."""
    idx = jnp.arange(memory.max_tasks)[:, None]
    return jnp.where(idx == memory.k, params["omega"]["w"][None], memory.omega)


def old_task_features(model, memory: TaskMemory, obs: Array) -> Array:
    """φ^i(s) from each frozen snapshot: obs [B, H, W, C] (shared) or [K_max, B, H, W, C]
    (one batch per task, s ∈ D^i_R) -> [K_max, B, d]. Unused slots give garbage (zeros params);
    mask them. A Python loop over the slots, not vmap: vmapping per-slot conv weights makes XLA
    emit a slow batched convolution (shared/notes/measured.md)."""
    out = []
    for i in range(memory.max_tasks):
        p_i = jax.tree_util.tree_map(lambda x: x[i], memory.phi)
        o = obs if obs.ndim == 4 else obs[i]
        out.append(model.apply({"params": {"phi": p_i}}, o, method=model.phi))
    return jnp.stack(out)


def feature_regression_inputs(model, params: PyTree, memory: TaskMemory, obs: Array) -> Tuple[Array, Array]:
    """(phi_old, phi_k_old), each [B, K_max, d], for vmapping ``losses.feature_transfer_loss``.

    phi_old = frozen φ^i(s^i) (targets), phi_k_old = current φ^k(s^i); obs as in
    ``old_task_features``. Differentiable w.r.t. params['phi'].
    """
    phi_old = old_task_features(model, memory, obs)
    if obs.ndim == 4:
        phi_k = model.apply({"params": params}, obs, method=model.phi)
        phi_k = jnp.broadcast_to(phi_k[None], phi_old.shape)
    else:
        K, B = obs.shape[:2]
        phi_k = model.apply({"params": params}, obs.reshape((K * B,) + obs.shape[2:]), method=model.phi).reshape(
            K, B, -1
        )
    return jnp.swapaxes(phi_old, 0, 1), jnp.swapaxes(phi_k, 0, 1)


def q_current_task(model, params: PyTree, memory: TaskMemory, obs: Array) -> Array:
    """Q^k(s, ·) = ψ^k(φ^k_s)ᵀω^k of the current stage, [B, A] (fp32): the acting policy."""
    return model.apply({"params": params}, obs, memory.k, method=model.q)


def q_values_all_tasks(model, params: PyTree, memory: TaskMemory, obs: Array, *, eq: int = 9) -> Array:
    """Q^i(s, ·) for every task slot with the current network, [K_max, B, A] (fp32).

    Slot k (current): ψ^k(φ^k_s)ᵀω^k. Slots i < k:
      eq=9: ψ^i(B^i φ^k_s)ᵀω^i with the preserved head from the memory (Eq. 9);
      eq=8: (B^i ψ^i(φ^k_s))ᵀω^i with the live head i, kept up to date by Eq. 10 (Eq. 8).
    Slots i > k are 0. Greedy action for task i: argmax over the last axis of row i.
    """
    variables = {"params": params}
    phi = model.apply(variables, obs, method=model.phi)  # [B, d]
    omegas = all_omegas(params, memory)  # [K, d]
    if eq == 9:
        b_phi = model.apply(variables, phi, method=model.map_features)  # [B, K, d]
        psi_old = model.apply({"params": {**params, "psi": memory.psi}}, b_phi, method=model.psi_all)  # [B, K, A, d]
        q_old = jnp.einsum("bkad,kd->kba", psi_old.astype(jnp.float32), omegas)
    elif eq == 8:
        psi = model.apply(variables, phi, method=model.psi_all).astype(jnp.float32)
        b_psi = jnp.einsum("kij,bkaj->bkai", params["B"]["w"].astype(jnp.float32), psi)
        q_old = jnp.einsum("bkad,kd->kba", b_psi, omegas)
    else:
        raise ValueError(f"eq must be 8 or 9, got {eq!r}")
    psi_k = model.apply(variables, phi, memory.k, method=model.psi).astype(jnp.float32)
    q_cur = jnp.einsum("bad,d->ba", psi_k, params["omega"]["w"].astype(jnp.float32))
    idx = jnp.arange(memory.max_tasks)[:, None, None]
    q = jnp.where(idx == memory.k, q_cur[None], q_old)
    return jnp.where(idx <= memory.k, q, 0.0)


# ----------------------------------------------------------------------------------------------
# What trains: whole-subtree masks (optax) and per-slot masks (stacked heads / maps).

TRAINABLE_MODES = ("all", "omega", "omega_psi", "psi", "fix_features", "fix_phi")


def trainable_mask(params: PyTree, mode: str) -> PyTree:
    """Bool tree over ``params`` (any of our networks), True = trained.

    "all"; "omega" (first kind of transfer, new goal in the same maze: only ω^k, Sec. IV);
    "omega_psi" (ω and θ_ψ, when the policy's feature expectations change too); "psi" (θ_ψ only,
    dynamics changed but rewards kept, Sec. V-B); "fix_features" (conv layers of φ frozen, the
    rest trained: DQN-FixFeature); "fix_phi" (all of φ, conv and the 512-unit layer, frozen).
    """
    if mode not in TRAINABLE_MODES:
        raise ValueError(f"mode must be one of {TRAINABLE_MODES}, got {mode!r}")

    def f(path, _):
        top = path[0].key
        if mode == "all":
            return True
        if mode == "omega":
            return top == "omega"
        if mode == "omega_psi":
            return top in ("omega", "psi")
        if mode == "psi":
            return top == "psi"
        if mode == "fix_phi":
            return top != "phi"
        return not (top == "phi" and str(path[1].key).startswith("conv_"))  # fix_features

    return jax.tree_util.tree_map_with_path(f, params)


def trainable_labels(params: PyTree, mode: str) -> PyTree:
    """'train' / 'freeze' labels for ``optax.multi_transform`` (see ``masked_optimizer``)."""
    return jax.tree_util.tree_map(lambda m: "train" if m else "freeze", trainable_mask(params, mode))


def masked_optimizer(
    optimizer: optax.GradientTransformation, params: PyTree, mode: str
) -> optax.GradientTransformation:
    """``optimizer`` on the trained leaves, zero updates on the frozen ones.

    Not ``optax.masked(optimizer, mask)``: that passes the *raw gradient* through as the update of
    the unmasked leaves, which would still move them.
    """
    return optax.multi_transform({"train": optimizer, "freeze": optax.set_to_zero()}, trainable_labels(params, mode))


def slot_update_mask(params: PyTree, memory: TaskMemory, train_old_heads: bool = True) -> PyTree:
    """Multiplicative 0/1 tree to apply to the *updates* (after the optimiser) of stage k.

    params['psi'] rows: 1 for the heads trained by Eq. 10 (i ≤ k, or only k when
    ``train_old_heads=False``); params['B']['w'] rows: 1 for the old tasks i < k only (B^k = I and
    unused slots stay fixed); every other leaf 1. Stacked slots are parts of one array, so an optax
    label tree cannot freeze them; masking updates (not gradients) also stops Adam momentum from
    moving a slot. Use: ``updates = jax.tree_util.tree_map(jnp.multiply, updates, mask)``.
    """
    head = sf_head_mask(memory, only_current=not train_old_heads)
    old = memory.mask.astype(jnp.float32)

    def f(path, x):
        top = path[0].key
        if top == "psi":
            return head.reshape((-1,) + (1,) * (x.ndim - 1)).astype(x.dtype)
        if top == "B":
            return old.reshape((-1,) + (1,) * (x.ndim - 1)).astype(x.dtype)
        return jnp.ones((), x.dtype)

    return jax.tree_util.tree_map_with_path(f, params)


def live_slot_rows(params: PyTree, k: int) -> PyTree:
    """Per leaf of the SF params, the leading rows that stage k can move (-1: the whole leaf):
    ψ^i for i <= k, B^i for i < k. Slots past them belong to tasks not yet begun: no loss reads
    them, so their gradients are zero, their Adam moments (fresh each stage) stay zero and
    ``slot_update_mask`` masks their updates; ``adam.Adam.step(live_rows=...)`` skips them."""

    def f(path, x):
        top = path[0].key
        return k + 1 if top == "psi" else k if top == "B" else -1

    return jax.tree_util.tree_map_with_path(f, params)
