"""The training program of one stage (one map of a task), PureJaxRL style.

    stage = make_stage(agent, net, run, env, k, old_envs)   # k: 0-based stage index
    ts = stage.init(rng, prev)          # prev: final TrainState of stage k-1, or None
    ts, m = stage.run_chunk(ts)         # one jitted lax.scan over run.chunk_steps env steps
    ev = stage.evaluate(ts, rng, task)  # the paper's periodic test on task i <= k
    row = stage.final_test(ts, task)    # 50 starts from run.test_seed: Table 1 columns
    evs = stage.evaluate_tasks(ts, rngs, tasks)  # several tasks' tests, one program (bench eval)
    stage.env_steps(ts) -> int
    tree = checkpoint_tree(ts); ts = stage.restore_checkpoint(tree)   # orbax-safe flat dict

See docs/DESIGN.md ("The trainer contract"). Choices where the paper is silent are listed here.

The chunk. ``run_chunk`` is ``lax.scan`` over ``ceil(run.chunk_steps / run.num_envs)``
iterations. An iteration: ε-greedy on Q (``acting``), one step of the ``run.num_envs``
auto-resetting envs, ``replay.add`` of the newest frame of each env's obs_t with a_t, r_t, the
terminal (goal) and truncated (step-limit) flags and ``first_t`` (obs_t is an episode's first
stack: ``info['steps'] == 0``), then the updates that are due.

SF-RL pays the reward on arrival. The env pays r_t on the step into the goal (or the collision)
and its auto-reset renders the next episode's first frame in place of the terminal one, so the
replay never sees the goal frame. The paper's literal Eq. 6 (cumulant φ(s_t), D_R = (s_t, r_t))
then cannot learn the goal: all actions in s share R(s), and facing the goal "stand" (V(s) > 0
forever) beats "forward" (terminal); docs/DESIGN.md has the measurement. So SF-RL steps the
envs with the same-step reset of ``wrappers.AutoReset.step_keeping_final_frame`` (one extra
render per env and step) and keeps the goal frame of every terminal step in ``TrainState.next_frames``
(``replay.GoalFrames``); the update rebuilds s_{t+1} from it, pairs r_t with s_{t+1} and uses the
cumulant φ(s_{t+1}) (losses' default ``cumulant="phi_t"``). DQN and supervised are unaffected.

Update schedule. The number of updates done after E env steps of a stage is exactly
``max(0, E - learning_starts) // update_every`` (the paper's "update u corresponds to env step
learning_starts + update_every * u"). After each iteration the trainer runs
``due - ts.updates`` updates in a ``lax.fori_loop`` with a traced trip count (a while loop), so
a fractional ratio num_envs / update_every (e.g. 6 envs, every 4 steps) alternates between
floor and ceil updates per iteration with no drift and no separate accumulator: ``ts.updates``
is the accumulator. Before ``learning_starts`` the trip count is 0, so no update runs at all
(not even a masked one): this is the learning_starts gate. With several seeds the counters of
seed 0 drive the loop (all seeds' counters are equal by construction), so the trip count is not
batched and the loop is a real loop under ``vmap``, not a select over both branches.

Seeds. With ``run.num_seeds > 1`` every TrainState leaf has a leading seed axis; the per-seed
pieces (acting + env step + replay write, and one update) are ``jax.vmap``ped inside the one
scan. Numeric hyperparameters live in ``ts.hp`` (float32 per seed): lr, gamma, eps_start,
eps_end, eps_decay_steps, eps_eval, recon_weight, b_weight, huber_delta; ``stage.init(...,
hparams={'lr': [1e-4, 3e-4]})`` sweeps them inside one program. Structural ones (batch size,
learning_starts, update_every, target_update_every, replay capacity) are static. ``init`` and
``evaluate`` take one key (split into the seeds') or [S] keys, seed i's own: the CLI gives each
seed the keys a one-seed run of that seed makes (``sfjax.cli.loop.Loop.key``). The CLI's sweeps
(``sweep.agent.lr=[...]``, sfjax/members.py) are this axis too: run.num_seeds is then the member
count (points x seeds) and each member's point comes in ``hparams``. ``make_stage(...,
devices=D)`` shards the axis over D local devices (``member_mesh``: a Mesh with a ``members``
axis): every program runs under ``shard_map`` on each device's members (no collective), its
arguments and outputs ``NamedSharding``-split on the leading axis; the sharded init is lax.map's
(one key is split into the members' first).

Stages. Stage k > 0 starts from ``prev`` according to ``agent.transfer``:
  none          ``prev`` is ignored: the stage is a fresh stage 0 on this map (task slot 0).
  sf_transfer   ``tasks.push_task`` (snapshot θ_φ^{k-1}, ψ^{k-1}, ω^{k-1} into the memory),
                ``tasks.init_stage_from`` (θ_φ, θ_d, all heads and B^{i<k} kept, ψ^k = ψ^{k-1},
                ω^k = ω^{k-1}, B^{>=k} = I), replay ``start_task(k)`` (old slots kept for Eq. 11).
  omega         the same bookkeeping; only ω^k trains (first kind of transfer).
  omega_psi     the same; ω^k and the ψ heads train.
  finetune      DQN / supervised: all params from k-1; DQN replay slot emptied.
  fix_features  DQN: as finetune with params['phi']['conv_*'] frozen.
In every case the optimiser states are fresh, the target network is a copy of the initial
online network, the envs are reset on the new map, the counters (env_steps, updates, episodes,
and so the ε schedule and the learning_starts gate) restart at 0.

Replay. ``agent.replay_capacity`` transitions per task, i.e. a ring of
``ceil(replay_capacity / num_envs)`` steps per env (at least 5). SF-RL keeps
``agent.max_tasks`` task slots (old tasks' reward data feed Eq. 11); DQN keeps one slot (its
transfer never reads old data). The supervised learner has no replay and no envs in its state.

Supervised learner. Its labelled set (``rollout.labelled_samples``, agent.supervised_samples
samples, 256 envs under A*) is built on first use from ``run.seed`` and k and kept on the Stage
(shared by all seeds: it is the best-case fixed dataset, and per-seed copies would multiply a
2.6 GB array), never in the TrainState. Its ``run_chunk`` takes no env steps: it advances an
env-step-equivalent counter by num_envs per iteration and runs exactly the updates an RL learner
would run by then, so its curve is already on the matched-updates axis of the paper
(env step learning_starts + update_every * u).

Tests. ``evaluate``: run.eval_steps env steps in total over run.eval_envs auto-resetting envs on
task's map (``old_envs[task]``, or ``env`` for task k), ε = hp['eps_eval'], the current network;
SF-RL with task slots uses Eq. 8 (live heads, ``train_old_heads``) or Eq. 9 (preserved heads) for
an old task (``agent.old_task_eq``), DQN and supervised the current network (no old heads).
Statistics are over the episodes that start within the window, each run to its end (see
``evaluate``: counting the episodes that end in it would drop every long one). ``final_test``: ``rollout.evaluate`` with
run.final_test_episodes starts drawn from ``PRNGKey(run.test_seed)``, the same starts for every
seed and stage.

Performance note (XLA:CPU only): convolution gradients inside a while loop / scan body run about
5x slower than the same update jitted alone (0.4 vs 2 ms for a tiny conv net; 3 vs 16 ms for the
test SF update); on GPU the one-program chunk is the fast path. CPU tests pay for it.

Metrics of a chunk (per seed; scalars, arrays [S] with seeds): the loss terms averaged over the
chunk's updates (NaN when none ran), ``episode_return`` / ``success_rate`` over the episodes
that ended in the chunk (NaN when none) and their count ``episodes``, ``epsilon`` (last
iteration), ``env_steps``, ``updates`` (stage totals), ``chunk_updates``.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Optional, Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sfjax.agent import acting
from sfjax.agent import networks as nets
from sfjax.agent import replay as replay_lib
from sfjax.agent import tasks
from sfjax.agent import update as update_lib
from sfjax.agent.config import VALID_TRANSFERS, AgentConfig, NetworkConfig, RunConfig
from sfjax.mazes import rollout
from sfjax.mazes.wrappers import batched
from sfjax.members import MEMBER_KEYS

PyTree = Any
f32, i32 = jnp.float32, jnp.int32

# the numbers of TrainState.hp, float32 per member: sfjax.members' explicit list of member-wise keys
HP_KEYS = MEMBER_KEYS


@struct.dataclass
class TrainState:
    """Everything a stage's training carries; a pytree of arrays (orbax / flax.serialization).

    params          variables['params'] of the agent's network
    target_params   SF-RL: θ⁻_ψ (params['psi'] layout); DQN: the full Q⁻ params; supervised: None;
                    in the compute dtype where ``compute_params`` is kept (only forward passes read it)
    opt_state       dict of optax states: SF-RL {'sf', 'feat'} ('sf' absent in 'omega' stages),
                    DQN {'q'}, supervised {'ce'}
    replay          ``replay.ReplayBuffer`` (None for supervised)
    next_frames     SF-RL: ``replay.GoalFrames``, the arrival frame of every
                    goal step (which the auto-reset never shows; elsewhere the replay's next frame
                    is the true one), a ring of ceil(cap * agent.goal_ring_fraction) per env and
                    task; else None.
    env_state       batched ``mazes.env.State`` of run.num_envs envs (None for supervised)
    memory          ``tasks.TaskMemory`` (SF-RL only, else None)
    hp              dict of float32 hyperparameters (see HP_KEYS)
    rng             uint32 [2] raw PRNG key; all training randomness is split from it (and from the
                    envs' own keys in env_state), so a restored state continues bit-identically
    env_steps, updates, episodes   int32 stage counters (supervised: env-step equivalents)
    compute_params  ``agent.weight_copy`` with a non-fp32 ``network.dtype``: the weights the forward
                    passes read, cast to that dtype (params' collections but the model's
                    ``fp32_params``), rewritten after every update; else None (update.py)
    """

    params: PyTree
    target_params: PyTree
    opt_state: PyTree
    replay: PyTree
    next_frames: PyTree
    env_state: PyTree
    memory: PyTree
    hp: dict
    rng: jax.Array
    env_steps: jax.Array
    updates: jax.Array
    episodes: jax.Array
    compute_params: PyTree = None


def default_hparams(agent: AgentConfig) -> dict:
    return {key: float(getattr(agent, key)) for key in HP_KEYS}


def build_model(agent: AgentConfig, net: NetworkConfig, env):
    """The network of ``agent.kind`` for ``env``'s observations (NetworkConfig -> Flax module)."""
    common = dict(
        num_actions=env.num_actions,
        conv_features=tuple(net.conv_features),
        conv_kernels=tuple(net.conv_kernels),
        conv_strides=tuple(net.conv_strides),
        feature_dim=net.feature_dim,
        depth_scale=net.depth_scale,
        dtype=jnp.dtype(net.dtype),
        conv_impl=getattr(net, "conv_impl", "xla"),
    )
    if agent.kind == "sf_rl":
        return nets.SFNetwork(
            obs_shape=tuple(env.observation_shape),
            decoder_widths=tuple(net.decoder_features),
            upsample=net.decoder_upsample,
            sf_hidden=net.psi_hidden,
            num_tasks=agent.max_tasks,
            phi_norm=agent.phi_norm == "l2",
            kernel_layout=getattr(net, "kernel_layout", "hwio"),
            **common,
        )
    if agent.kind == "dqn":
        return nets.DQNNetwork(**common)
    if agent.kind == "supervised":
        return nets.SupervisedNetwork(**common)
    raise ValueError(f"unknown agent.kind {agent.kind!r}")


def make_learner(agent: AgentConfig, model, k: int, dummy_obs):
    """The learner (update.py) of ``agent.kind`` for stage k of ``model``; ``dummy_obs`` [1, ...]
    gives DQN's parameter shapes (its frozen-layer mask)."""
    if agent.kind == "sf_rl":
        return update_lib.SFLearner(agent, model, k)
    if agent.kind == "dqn":
        abstract = jax.eval_shape(model.init, jax.random.PRNGKey(0), dummy_obs)["params"]
        return update_lib.DQNLearner(agent, model, k, abstract)
    return update_lib.SupervisedLearner(agent, model, k)


def old_task_eqs(learner, task: int, k: int) -> tuple:
    """``Stage.old_task_eqs`` of stage k's ``learner``: (8, 9) or (9, 8), the configured one
    (agent.old_task_eq) first, for an SF-RL old task (task < k) with task slots, else ()."""
    if isinstance(learner, update_lib.SFLearner) and learner.uses_slots and task < k:
        return (learner.eq, 9 if learner.eq == 8 else 8)
    return ()


def _raw_key(rng) -> jax.Array:
    rng = jnp.asarray(rng) if not isinstance(rng, jax.Array) else rng
    if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(rng)
    return rng


def _nan_div(num, den):
    return jnp.where(den > 0, num / jnp.maximum(den, 1), jnp.nan).astype(f32)


class Stage:
    """One stage's compiled programs; build with :func:`make_stage`."""

    def __init__(
        self,
        agent: AgentConfig,
        net: NetworkConfig,
        run: RunConfig,
        env,
        k: int,
        old_envs: Sequence = (),
        max_traces: Optional[int] = None,
        devices: Optional[int] = None,
    ):
        if agent.transfer not in VALID_TRANSFERS.get(agent.kind, ()):
            raise ValueError(
                f"agent.transfer={agent.transfer!r} is not valid for agent {agent.kind!r}; "
                f"choose one of {', '.join(VALID_TRANSFERS.get(agent.kind, ()))}"
            )
        if agent.kind == "sf_rl" and k > 0 and agent.transfer in update_lib.SF_SLOT_TRANSFERS and k >= agent.max_tasks:
            raise ValueError(f"stage k={k} needs task slot {k} but agent.max_tasks={agent.max_tasks}")
        old_envs = tuple(old_envs or ())
        if len(old_envs) < k:
            raise ValueError(f"stage k={k} needs old_envs for tasks 0..{k - 1}, got {len(old_envs)}")
        self.agent, self.net, self.run, self.env, self.k = agent, net, run, env, k
        self.old_envs = old_envs[:k]
        self.kind = agent.kind
        self.transfer = agent.transfer if k > 0 else "none"
        self.from_prev = self.transfer != "none"
        self.num_seeds = run.num_seeds
        self.num_envs = run.num_envs
        self.iterations = max(1, math.ceil(run.chunk_steps / run.num_envs))
        self.capacity = max(replay_lib.STACK + 1, math.ceil(agent.replay_capacity / run.num_envs))
        # goal frames kept per env (replay.GoalFrames): a terminal step every 1 / goal_ring_fraction
        # steps or rarer loses none (episodes here take 5-500 steps)
        self.goal_ring = math.ceil(self.capacity * agent.goal_ring_fraction)
        self.model = build_model(agent, net, env)
        self.obs_shape = tuple(env.observation_shape)
        self.obs_dtype = env.obs_dtype
        # what the replay stores: uint8 images as they are, float (depth) frames as replay_float_dtype
        self.store_dtype = (
            self.obs_dtype if np.dtype(self.obs_dtype) == np.uint8 else np.dtype(agent.replay_float_dtype)
        )
        self.channels = env.frame_shape[-1]
        self._dummy_obs = jnp.zeros((1,) + self.obs_shape, self.obs_dtype)
        self.learner = make_learner(agent, self.model, k, self._dummy_obs)
        self.venv = batched(env)
        self.keep_next_frames = agent.kind == "sf_rl"
        self._dataset = None
        smap = jax.vmap if self.num_seeds > 1 else (lambda f, **kw: f)
        self._smap = smap
        self.mesh = member_mesh(self.num_seeds, devices)
        self._init_fn = self._members_jit(self._init_all, n_args=3)
        chunk = self._chunk_supervised if self.kind == "supervised" else self._chunk_rl
        if max_traces is not None:
            chunk = chex.assert_max_traces(chunk, n=max_traces)
        shared = (1,) if self.kind == "supervised" else ()  # the labelled set: one copy on every device
        self._chunk_fn = self._members_jit(chunk, n_args=2 if shared else 1, shared=shared, donate_argnums=0)
        self._eval_fns, self._test_fns = {}, {}

    # ---- helpers ----------------------------------------------------------------------------
    def _scalar(self, x):
        """Seed 0's copy of a counter (all seeds' counters are equal)."""
        return x[0] if self.num_seeds > 1 else x

    def _per_seed(self, x, like):
        """``x`` once per member of ``like`` (a per-member counter: the device's own members)."""
        return jnp.broadcast_to(x, like.shape) if self.num_seeds > 1 else x

    def _members_jit(self, fn, n_args: int, shared: tuple = (), **jit_kw):
        """``jax.jit(fn)``; with a mesh (``devices`` > 1) ``fn`` runs under ``shard_map`` on each
        device's own members (the leading axis of every argument but those in ``shared``, which
        every device gets whole, and of every output): no collective, and each device's program is
        the vmapped one of members / devices members."""
        if self.mesh is None:
            return jax.jit(fn, **jit_kw)
        from jax.sharding import NamedSharding, PartitionSpec as P

        specs = tuple(P() if i in shared else P(MEMBERS) for i in range(n_args))
        body = jax.shard_map(fn, mesh=self.mesh, in_specs=specs, out_specs=P(MEMBERS), check_vma=False)
        shard = lambda spec: NamedSharding(self.mesh, spec)
        return jax.jit(body, in_shardings=tuple(map(shard, specs)), out_shardings=shard(P(MEMBERS)), **jit_kw)

    def task_env(self, task: int):
        if not 0 <= task <= self.k:
            raise ValueError(f"task must be in 0..{self.k} for stage {self.k}, got {task}")
        return self.env if task == self.k else self.old_envs[task]

    @property
    def dataset(self):
        """(obs [M, ...], A* actions [M]) for the supervised learner, built once from run.seed, k."""
        if self.kind != "supervised":
            return None
        if self._dataset is None:
            rng = jax.random.fold_in(jax.random.PRNGKey(self.run.seed), 7919 + self.k)
            gen = jax.jit(
                lambda r: rollout.labelled_samples(
                    self.env, r, self.agent.supervised_samples, min(256, self.agent.supervised_samples)
                )
            )
            self._dataset = gen(rng)
        return self._dataset

    # ---- init -------------------------------------------------------------------------------
    def _init_one(self, rng, prev, hp):
        agent = self.agent
        k_net, k_env, k_state = jax.random.split(rng, 3)
        memory, rep, env_state = None, None, None
        if prev is None:
            params = self.learner.init_params(k_net, self._dummy_obs)
            if self.kind == "sf_rl":
                memory = tasks.new_memory(params)
            if self.kind != "supervised":
                rep = replay_lib.init(
                    self.capacity,
                    self.num_envs,
                    self.env.frame_shape,
                    self.store_dtype,
                    num_tasks=agent.max_tasks if self.kind == "sf_rl" else 1,
                )
        elif self.kind == "sf_rl":
            memory = tasks.push_task(prev.memory, prev.params, prev.memory.k)
            params = tasks.init_stage_from(prev.params, memory.k)
            rep = replay_lib.start_task(prev.replay, memory.k)
        else:
            params = prev.params
            if self.kind == "dqn":
                rep = replay_lib.start_task(prev.replay, 0)
        if self.kind != "supervised":
            env_state = self.venv.reset(jax.random.split(k_env, self.num_envs))
        next_frames = None
        if self.keep_next_frames:
            if prev is not None and getattr(prev, "next_frames", None) is not None:
                next_frames = replay_lib.goal_start_task(prev.next_frames, memory.k)
            else:
                next_frames = replay_lib.goal_init(rep, self.goal_ring)
        zero = jnp.zeros((), i32)
        return TrainState(
            params=params,
            target_params=self.learner.init_target(params),
            opt_state=self.learner.init_opt(params),
            replay=rep,
            next_frames=next_frames,
            env_state=env_state,
            memory=memory,
            hp=hp,
            rng=k_state,
            env_steps=zero,
            updates=zero,
            episodes=zero,
            compute_params=self.learner.working_copy(params),
        )

    def _init_all(self, rng, prev, hp):
        if self.num_seeds == 1:
            return self._init_one(rng, prev, hp)
        if rng.ndim == 2:
            # [S] keys (the CLI's, sfjax.cli.loop.Loop.key), seed i's own: lax.map, not vmap, since the
            # params' 'rbg' init key (update.init_key) draws other bits when batched and seed i must be
            # the one-seed init of its key. Once a stage, so the loop costs nothing that matters.
            return jax.lax.map(lambda x: self._init_one(*x), (rng, prev, hp))
        # one key, split into the seeds' (vmapped as before, so scripts' published runs stay bit-exact)
        rngs = jax.random.split(rng, self.num_seeds)
        return jax.vmap(self._init_one, in_axes=(0, None if prev is None else 0, 0))(rngs, prev, hp)

    def _check_seed_keys(self, rng, where: str):
        """A key is one raw key [2], or with vmapped seeds one per seed [num_seeds, 2]."""
        if rng.ndim == 1 or (rng.ndim == 2 and self.num_seeds > 1 and rng.shape[0] == self.num_seeds):
            return
        raise ValueError(
            f"{where}: a key of shape {tuple(rng.shape)}; give one key, or with run.num_seeds="
            f"{self.num_seeds} > 1 one key per seed ([{self.num_seeds}, 2])"
        )

    def _hparams(self, hparams):
        hp = default_hparams(self.agent)
        for key, value in (hparams or {}).items():
            if key not in hp:
                raise ValueError(f"unknown hyperparameter {key!r}; valid: {', '.join(HP_KEYS)}")
            hp[key] = value
        shape = (self.num_seeds,) if self.num_seeds > 1 else ()
        return {key: jnp.broadcast_to(jnp.asarray(v, f32), shape) for key, v in hp.items()}

    def init(self, rng, prev: Optional[TrainState] = None, hparams: Optional[dict] = None) -> TrainState:
        """A fresh TrainState for this stage (see the module doc for what comes from ``prev``).

        hparams: optional overrides of HP_KEYS, each a scalar or one value per seed.
        """
        rng = _raw_key(rng)
        self._check_seed_keys(rng, "init")
        if self.mesh is not None and rng.ndim == 1:
            # the sharded init is each member's own (lax.map): one key becomes the members' keys first
            rng = jax.random.split(rng, self.num_seeds)
        if not self.from_prev:
            prev = None
        elif prev is None:
            raise ValueError(
                f"stage {self.k} with transfer={self.transfer!r} needs prev, the final TrainState of the previous stage"
            )
        elif self.kind == "sf_rl":
            ks = np.unique(np.asarray(prev.memory.k))
            if ks.tolist() != [self.k - 1]:
                raise ValueError(
                    f"prev's task memory is at task {ks.tolist()}, stage k={self.k} needs "
                    f"{self.k - 1}: every earlier stage must use a task-slot transfer"
                )
        return self._init_fn(rng, prev, self._hparams(hparams))

    def abstract_state(self) -> PyTree:
        """ShapeDtypeStruct tree of this stage's TrainState (e.g. the target of an orbax restore)."""
        hp = self._hparams(None)
        rng = jax.random.PRNGKey(0)
        prev = None
        if self.from_prev:
            prev = jax.eval_shape(lambda r, h: self._init_all(r, None, h), rng, hp)
        return jax.eval_shape(self._init_all, rng, prev, hp)

    def abstract_state_without_copy(self) -> PyTree:
        """``abstract_state()`` as a checkpoint saved without the weights' working copy holds it
        (``agent.weight_copy=false``, or saved before the copy existed): no ``compute_params``, ψ⁻ in
        the weights' fp32. Restore into it, then ``learner.kept``."""
        a = self.abstract_state()
        fp32 = lambda x: jax.ShapeDtypeStruct(x.shape, f32)
        return a.replace(compute_params=None, target_params=jax.tree_util.tree_map(fp32, a.target_params))

    def abstract_checkpoint(self) -> dict:
        """``checkpoint_tree`` of ``abstract_state()``: the orbax restore target."""
        return checkpoint_tree(self.abstract_state())

    def restore_checkpoint(self, tree: dict) -> TrainState:
        """The TrainState from a ``checkpoint_tree`` dict (e.g. restored by orbax).

        Leaves come back uncommitted, like jit outputs: orbax returns arrays committed to a device,
        and jit keys its executables on committedness, so ``run_chunk`` would compile a second time.
        """
        flat, treedef = jax.tree_util.tree_flatten_with_path(self.abstract_state())
        leaves = []
        for p, a in flat:
            if np.prod(a.shape) > 0:
                x = tree[_path_name(p)]
                if isinstance(x, jax.Array) and x.committed:
                    x = np.asarray(x)
                x = jnp.asarray(x) if self.mesh is None else jax.device_put(x, member_sharding(self.mesh))
                if x.shape != a.shape or x.dtype != a.dtype:
                    raise ValueError(
                        f"checkpoint leaf {_path_name(p)}: {x.shape} {x.dtype}, this stage needs {a.shape} {a.dtype}"
                    )
                leaves.append(x)
            else:
                leaves.append(jnp.zeros(a.shape, a.dtype))
        return jax.tree_util.tree_unflatten(treedef, leaves)

    # ---- the chunk ----------------------------------------------------------------------------
    def _act_one(self, ts: TrainState):
        agent = self.agent
        rng, k_act, k_reset = jax.random.split(ts.rng, 3)
        eps = acting.epsilon(ts.env_steps, ts.hp, agent.learning_starts)
        obs = ts.env_state.obs
        q = self.learner.q_act(self.learner.forward_params(ts), ts.memory, obs)
        action = acting.eps_greedy(k_act, q, eps)
        first = ts.env_state.info["steps"] == 0
        next_frames = ts.next_frames
        if self.keep_next_frames:
            nxt, final_frame = self.venv.step_keeping_final_frame(
                ts.env_state, action, jax.random.split(k_reset, self.num_envs)
            )
            # only goal arrivals: elsewhere the replay's next frame is the true one
            next_frames = replay_lib.goal_add(next_frames, ts.replay, final_frame, nxt.info["success"])
        else:
            nxt = self.venv.step(ts.env_state, action)
        rep = replay_lib.add(
            ts.replay, obs[..., -self.channels :], action, nxt.reward, nxt.info["success"], nxt.info["truncated"], first
        )
        done = nxt.done
        n_done = jnp.sum(done).astype(i32)
        info = dict(
            ret_sum=jnp.sum(jnp.where(done, nxt.metrics["episode_return"], 0.0)).astype(f32),
            n_done=n_done,
            n_succ=jnp.sum(done & nxt.info["success"]).astype(i32),
            eps=eps,
        )
        ts = ts.replace(
            env_state=nxt,
            replay=rep,
            next_frames=next_frames,
            rng=rng,
            env_steps=ts.env_steps + self.num_envs,
            episodes=ts.episodes + n_done,
        )
        return ts, info

    def _updates_due(self, ts, data):
        """Runs the updates due after this iteration; returns (ts, summed losses, count)."""
        agent = self.agent
        upd = self._smap(lambda t: self.learner.update(t, data))
        due = jnp.maximum(self._scalar(ts.env_steps) - agent.learning_starts, 0) // agent.update_every
        n = (due - self._scalar(ts.updates)).astype(i32)
        zeros = {key: jnp.zeros(ts.env_steps.shape, f32) for key in self.learner.loss_keys}

        def body(_, carry):
            t, sums = carry
            t, losses = upd(t)
            return t, jax.tree_util.tree_map(jnp.add, sums, losses)

        ts, sums = jax.lax.fori_loop(0, n, body, (ts, zeros))
        return ts, sums, n

    def _chunk_rl(self, ts: TrainState):
        act = self._smap(self._act_one)

        def iteration(ts, _):
            ts, info = act(ts)
            ts, sums, n = self._updates_due(ts, None)
            return ts, (info, sums, n)

        ts, (info, sums, n) = jax.lax.scan(iteration, ts, None, length=self.iterations)
        n_upd = jnp.sum(n)
        n_done = jnp.sum(info["n_done"], 0)
        metrics = {key: _nan_div(jnp.sum(v, 0), n_upd) for key, v in sums.items()}
        metrics.update(
            episode_return=_nan_div(jnp.sum(info["ret_sum"], 0), n_done),
            success_rate=_nan_div(jnp.sum(info["n_succ"], 0), n_done),
            episodes=n_done,
            epsilon=info["eps"][-1],
            env_steps=ts.env_steps,
            updates=ts.updates,
            chunk_updates=self._per_seed(n_upd, ts.env_steps),
        )
        return ts, metrics

    def _chunk_supervised(self, ts: TrainState, data):
        def iteration(ts, _):
            ts = ts.replace(env_steps=ts.env_steps + self.num_envs)
            ts, sums, n = self._updates_due(ts, data)
            return ts, (sums, n)

        ts, (sums, n) = jax.lax.scan(iteration, ts, None, length=self.iterations)
        n_upd = jnp.sum(n)
        metrics = {key: _nan_div(jnp.sum(v, 0), n_upd) for key, v in sums.items()}
        metrics.update(env_steps=ts.env_steps, updates=ts.updates, chunk_updates=self._per_seed(n_upd, ts.env_steps))
        return ts, metrics

    def run_chunk(self, ts: TrainState):
        """One jitted chunk; ``ts`` is donated (its buffers are reused: do not use it afterwards)."""
        if self.kind == "supervised":
            return self._chunk_fn(ts, self.dataset)
        return self._chunk_fn(ts)

    def env_steps(self, ts: TrainState) -> int:
        return int(np.asarray(ts.env_steps).reshape(-1)[0])

    # ---- tests --------------------------------------------------------------------------------
    def _eval_loops(self, params, memory, hp, keys, tasks: tuple):
        """The periodic tests of ``tasks`` (raw keys [len(tasks), 2], one per task) as one while
        loop: each iteration steps every task's run.eval_envs envs until every task's test has
        ended. Each task's statistics are those of its test run alone (the same keys, steps and
        counts as a loop of its own): only the iterations are shared, which is the point, since each
        is a latency-bound env step of a small batch (a transfer stage tests k + 1 maps at every
        point). Returns one dict per task."""
        run = self.run
        n_env = run.eval_envs
        window = max(1, math.ceil(run.eval_steps / n_env))  # iterations in which counted episodes start
        zero = jnp.zeros((), f32)
        envs = {task: self.task_env(task) for task in tasks}
        venvs = {task: batched(env) for task, env in envs.items()}

        def start(task, key):
            k_reset, k_run = jax.random.split(key)
            s0 = venvs[task].reset(jax.random.split(k_reset, n_env))
            return s0, k_run, dict(n=zero, ret=zero, ret2=zero, succ=zero, steps=zero)

        def live(task, s, t):
            # an episode in progress took its first step at iteration t - info['steps'] and counts if
            # that is < window (a done env resets at t: its next episode starts at t + 1)
            pending = jnp.any(~s.done & (t - s.info["steps"] < window))
            return (t < window) | (pending & (t < window + envs[task].step_limit + 1))

        def advance(task, loop, t):
            s, key, sums = loop
            key, k = jax.random.split(key)
            q = self.learner.q_task(params, memory, s.obs, task, self.k)
            s2 = venvs[task].step(s, acting.eps_greedy(k, q, hp["eps_eval"]))
            length = s2.metrics["episode_steps"]
            counted = (s2.done & (t + 1 - length < window)).astype(f32)  # began inside the window
            ret = s2.metrics["episode_return"].astype(f32)
            add = dict(
                n=counted,
                ret=counted * ret,
                ret2=counted * ret * ret,
                succ=counted * s2.info["success"].astype(f32),
                steps=counted * length.astype(f32),
            )
            return s2, key, {key_: sums[key_] + jnp.sum(v) for key_, v in add.items()}

        def cond(carry):
            loops, t = carry
            return functools.reduce(jnp.logical_or, [live(task, loop[0], t) for task, loop in zip(tasks, loops)])

        def body(carry):
            loops, t = carry
            # A task whose test has ended steps on with the others: its sums cannot change, since
            # every episode that began in the window has ended and later ones are never counted.
            return tuple(advance(task, loop, t) for task, loop in zip(tasks, loops)), t + 1

        loops0 = tuple(start(task, keys[j]) for j, task in enumerate(tasks))
        loops, _ = jax.lax.while_loop(cond, body, (loops0, jnp.zeros((), i32)))
        results = []
        for _, _, sums in loops:
            n = sums["n"]
            mean = _nan_div(sums["ret"], n)
            var = jnp.maximum(_nan_div(sums["ret2"], n) - jnp.square(mean), 0.0)
            results.append(
                dict(
                    reward_mean=mean,
                    reward_std=jnp.sqrt(var),
                    episodes=n.astype(i32),
                    success_rate=_nan_div(sums["succ"], n),
                    steps_mean=_nan_div(sums["steps"], n),
                )
            )
        return tuple(results)

    def evaluate(self, ts: TrainState, rng, task: int) -> dict:
        """The periodic test on task's map: the episodes that start within run.eval_steps env steps
        of run.eval_envs auto-resetting envs (eval_steps / eval_envs steps each), every one run to its
        end (at most the map's step limit more), ε = hp['eps_eval'], the current network and task's
        head. Counting episodes that *end* in the window instead drops every one longer than the
        window (312 steps per env on 500-step maps), which made failing policies look good.
        Floats (one seed) or numpy arrays [S]."""
        return self.evaluate_tasks(ts, [rng], [task])[0]

    def evaluate_tasks(self, ts: TrainState, rngs: Sequence, tasks: Sequence[int]) -> list[dict]:
        """``[evaluate(ts, rng, task) for rng, task in zip(rngs, tasks)]``, the same numbers, as one
        program whose loop steps all tasks' envs together (``_eval_loops``): the test iterations of a
        stage that tests several maps are shared instead of run one map after another."""
        tasks = tuple(int(t) for t in tasks)
        if len(rngs) != len(tasks) or not tasks:
            raise ValueError(f"evaluate_tasks: {len(rngs)} keys for tasks {tasks} (one key per task, at least one)")
        keys = [_raw_key(r) for r in rngs]
        for r in keys:
            self._check_seed_keys(r, "evaluate_tasks")
        if len({r.ndim for r in keys}) > 1:
            raise ValueError("evaluate_tasks: give every task one key, or every task [num_seeds] keys, not a mix")
        keys = np.stack([np.asarray(r) for r in keys])  # on the host: no one-op program to compile
        out = jax.device_get(self._eval_fn(tasks)(ts.params, ts.memory, ts.hp, keys))
        if self.num_seeds == 1:
            return [{key: (int(v) if key == "episodes" else float(v)) for key, v in o.items()} for o in out]
        return [{key: np.asarray(v) for key, v in o.items()} for o in out]

    def _eval_fn(self, tasks: tuple):
        """The jitted periodic-test program of the tuple ``tasks``, made once."""
        for task in tasks:
            self.task_env(task)
        if tasks not in self._eval_fns:
            fn = lambda p, m, h, keys: self._eval_loops(p, m, h, keys, tasks)
            if self.num_seeds > 1:
                inner = self._members_jit(jax.vmap(fn), n_args=4)
                # keys [T, S, 2]: each seed's own (Loop.key); [T, 2]: each task's key split into one
                # per seed, as a test of its own splits it
                fn = lambda p, m, h, keys: inner(
                    p,
                    m,
                    h,
                    jnp.swapaxes(keys, 0, 1)
                    if keys.ndim == 3
                    else jnp.stack([jax.random.split(keys[j], self.num_seeds) for j in range(len(tasks))], axis=1),
                )
            self._eval_fns[tasks] = jax.jit(fn)
        return self._eval_fns[tasks]

    def _test_one(self, params, memory, hp, task, eq=None):
        def policy(state, rng):
            q = self.learner.q_task(params, memory, state.obs[None], task, self.k, eq=eq)
            return acting.eps_greedy(rng, q, hp["eps_eval"])[0]

        return rollout.evaluate(
            self.task_env(task), policy, jax.random.PRNGKey(self.run.test_seed), self.run.final_test_episodes
        )

    def old_task_eqs(self, task: int) -> tuple:
        """The test-time equations an old task can be tested with, the configured one
        (agent.old_task_eq) first: (8, 9) or (9, 8) for an SF-RL stage with task slots and task < k,
        else ()."""
        return old_task_eqs(self.learner, task, self.k)

    def final_test(self, ts: TrainState, task: int, eq: Optional[int] = None):
        """Table 1: run.final_test_episodes episodes from starts drawn with run.test_seed; ``eq``
        (8 or 9, one of ``old_task_eqs(task)``) overrides agent.old_task_eq for an old task.

        Returns ``EpisodeStats.summary()`` (one seed) or a list of them, one per seed."""
        stats = jax.device_get(self._final_test_fn(task, eq)(ts.params, ts.memory, ts.hp))
        if self.num_seeds == 1:
            return rollout.EpisodeStats(*stats).summary()
        return [rollout.EpisodeStats(*(x[s] for x in stats)).summary() for s in range(self.num_seeds)]

    def with_test_eps(self, ts: TrainState, eps: float) -> TrainState:
        """``ts`` whose tests act at ε = ``eps`` (hp['eps_eval'] is an argument of the test
        programs, so nothing compiles again; the product keeps the value's sharding)."""
        return ts.replace(hp={**ts.hp, "eps_eval": ts.hp["eps_eval"] * 0 + eps})

    def _final_test_fn(self, task: int, eq: Optional[int] = None):
        """The jitted final-test program of (task, eq), made once."""
        self.task_env(task)
        eqs = self.old_task_eqs(task)
        if eq is not None and eq not in eqs:
            raise ValueError(f"final_test: eq={eq} is not one of {eqs} for task {task}")
        if eqs and eq == eqs[0]:
            eq = None  # the configured equation: the same program as no eq
        if (task, eq) not in self._test_fns:
            fn = lambda p, m, h: self._test_one(p, m, h, task, eq)
            self._test_fns[(task, eq)] = (
                self._members_jit(jax.vmap(fn), n_args=3) if self.num_seeds > 1 else jax.jit(fn)
            )
        return self._test_fns[(task, eq)]

    def compile_jobs(self, ts: TrainState, tasks: Optional[Sequence[int]] = None) -> dict:
        """{part: [job, ...]}: zero-argument callables that each compile one of this stage's programs
        for states shaped like ``ts`` (only shapes are read; ``ts`` may be abstract), in the order a
        stage needs them: 'eval' (the periodic test of each of ``tasks``, default 0..k), 'chunk' (``run_chunk``; RL
        learners: the supervised learner's takes its dataset, built on first use), 'final' (every
        final-test program: each of ``tasks``, each test-time equation). The jitted functions are made here,
        in the caller's thread, so the jobs only lower and compile and may run in other threads
        (``sfjax.train`` runs them beside the stage's first tests, run.background_compile); a later
        call of the program finds it compiled (jit reuses an AOT-compiled executable of the same
        lowering) instead of compiling it in the loop's critical path."""
        tasks = tuple(range(self.k + 1) if tasks is None else tasks)
        spec = shapes_of((ts.params, ts.memory, ts.hp))
        if self.mesh is not None:  # the shardings the calls will have (else the calls compile again)
            on_mesh = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=member_sharding(self.mesh))
            spec = jax.tree_util.tree_map(on_mesh, spec)
        key = shapes_of(_raw_key(jax.random.PRNGKey(0)))
        keys = lambda n: jax.ShapeDtypeStruct((n,) + key.shape, key.dtype)
        compile_ = lambda fn, *args: lambda: fn.lower(*args).compile()
        jobs = dict(
            eval=[compile_(self._eval_fn((t,)), *spec, keys(1)) for t in tasks],
            chunk=[],
            final=[
                compile_(self._final_test_fn(task, eq), *spec)
                for task in tasks
                for eq in self.old_task_eqs(task) or (None,)
            ],
        )
        if self.kind != "supervised":
            jobs["chunk"].append(compile_(self._chunk_fn, shapes_of(ts)))
        return jobs

    def precompile_tests(self, ts: TrainState) -> int:
        """Compiles every final-test program of this stage (``compile_jobs(ts)['final']``) here, at
        once. Returns the count."""
        jobs = self.compile_jobs(ts)["final"]
        for job in jobs:
            job()
        return len(jobs)


MEMBERS = "members"  # the mesh axis of the members (vmapped seeds and sweep points)


def member_mesh(num_members: int, devices: Optional[int]):
    """The ``members`` Mesh of the first ``devices`` local devices, None for one device. The members
    must split evenly (each device runs members / devices of them)."""
    if devices is None or devices == 1:
        return None
    local = jax.local_devices()
    if not 1 <= devices <= len(local):
        raise ValueError(f"devices={devices}: this process has {len(local)} local device(s)")
    if num_members % devices:
        raise ValueError(
            f"{num_members} member(s) do not split over {devices} devices: use a member count divisible by "
            f"the device count (run.num_seeds x sweep points), or fewer devices"
        )
    return jax.sharding.Mesh(np.array(local[:devices]), (MEMBERS,))


def member_sharding(mesh):
    """The leading (member) axis split over ``mesh``'s devices."""
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(MEMBERS))


def shapes_of(tree: PyTree) -> PyTree:
    """``tree`` with every leaf a ``jax.ShapeDtypeStruct`` (shape, dtype, weak type): what ``lower``
    needs, holding no buffer (so it outlives a donated state)."""
    return jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=getattr(x, "weak_type", False)), tree
    )


def _path_name(path) -> str:
    parts = []
    for k in path:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return ".".join(parts)


def checkpoint_tree(ts: TrainState) -> dict:
    """A flat {dotted path: array} dict of the state's non-empty leaves, for orbax.

    orbax refuses zero-size arrays, and mjx.Data has some (e.g. ``act`` for a model without
    actuator activations); they carry no data and are rebuilt by ``Stage.restore_checkpoint``.
    """
    flat = jax.tree_util.tree_flatten_with_path(ts)[0]
    return {_path_name(p): x for p, x in flat if np.prod(np.shape(x)) > 0}


def make_stage(
    agent: AgentConfig,
    net: NetworkConfig,
    run: RunConfig,
    env,
    k: int,
    old_envs: Sequence = (),
    *,
    max_traces: Optional[int] = None,
    devices: Optional[int] = None,
) -> Stage:
    """The programs of stage ``k`` (0-based) on ``env``; ``old_envs[i]`` is task i's env (i < k).

    max_traces: if set, ``run_chunk``'s function is wrapped in ``chex.assert_max_traces`` (tests).
    devices: shard the run.num_seeds members over this many local devices (``member_mesh``).
    """
    return Stage(agent, net, run, env, k, old_envs, max_traces, devices)
