"""Device-resident replay for N lock-step environments, storing each frame once, per task.

Pure functions over a :class:`ReplayBuffer` pytree (``flax.struct.dataclass``), in the style of
PureJaxRL / dejax: ``add`` / ``sample`` / ``start_task`` contain no
Python control flow on data, so they can be jitted, vmapped (e.g. over seeds) and put inside
``lax.scan``. Shapes are all static, so a jitted ``add`` or ``sample`` is traced once.

Feeding (one call per env step, all N envs at once)
----------------------------------------------------
The trainer holds obs_t (the 4-frame stack, see docs/DESIGN.md), picks a_t, steps the batched
auto-resetting env and gets r_t, terminal_t, truncated_t, obs_{t+1}. It then calls::

    buffer = add(buffer, frame_t, a_t, r_t, terminal_t, truncated_t, first_t)

with ``frame_t = obs_t[..., -C:]`` (the newest frame only, [N, H, W, C]) and ``first_t`` true
iff frame_t is the first frame of its episode (right after a reset; the very first add of a
task slot is treated as an episode start even if the flag is missing). frame_{t+1} arrives
with the next call. Because the env auto-resets, the frame observed after a done step is the
first frame of the next episode; the frame the episode ended on is never stored.

Storage layout
--------------
Time-major ring per env, with a fixed task axis of size K = ``num_tasks``::

    frames       [K, capacity, N, H, W, C]  uint8 (grayscale / RGB) or float16 / float32 (depth)
    actions      [K, capacity, N]           int32
    rewards      [K, capacity, N]           float32  (r_t, the reward after a_t)
    terminals    [K, capacity, N]           bool
    truncations  [K, capacity, N]           bool
    firsts       [K, capacity, N]           bool
    counts       [K]                        int32    (add() calls into that task slot)
    task         []                         int32    (the slot add() writes to)

(``GoalFrames`` beside it keeps, for reward-on-arrival SF-RL, the frame each goal step arrived
at, which the auto-reset never writes here; every other next frame is the replay's own.)

Absolute step t of task k lives at slot ``t % capacity``. Time-major makes ``add`` a single
contiguous ``dynamic_update_slice`` of N frames; sampling is a gather by (slot, env). All N
envs step in lock-step, so one counter per task serves all envs. Memory per transition is
``H*W*C*itemsize + 4 + 4 + 3`` bytes (frame, action, reward, 3 flags): 4107 B for 64x64
grayscale uint8, i.e. 262,848 B (256.7 KiB) per env step with N = 64 envs, versus
2 x 16,384 B per transition for storing (s, s') stacks -- 8x less.

Memory note: jit ``add`` with ``donate_argnums=0`` (or call it inside a scan / a jitted train
step that carries the buffer) so XLA updates the ring in place instead of copying it.

Sampling transitions D_T (Eq. 6 / Eq. 10)
------------------------------------------
``sample`` draws (s_t, a_t, r_t, discount_t, s_{t+1}) uniformly over the valid (t, env) pairs of
one task. A stack s_t = [x_{t-3}, x_{t-2}, x_{t-1}, x_t] (oldest first, channels last, dtype of
the storage) is rebuilt by index; positions before the episode start repeat the episode's first
frame, exactly like the env's reset, which fills the stack with 4 copies of the first frame.
s_{t+1} is the stack ending at t+1. An index t is valid iff

* its next frame has been written: t <= count - 2;
* nothing it reads has been overwritten: once the ring has wrapped (count > capacity) the oldest
  retained step is count - capacity, and we require t - 3 >= count - capacity (conservative:
  it also drops the <= 3 steps just after the wrap point whose episode began later; that is 3
  of ``capacity`` slots per env);
* it is not a truncated step: there the next stored frame is the first frame of the *next*
  episode (auto-reset) and the true s_{t+1} was never stored, so the bootstrap target would be
  wrong; we drop these transitions instead of bootstrapping wrongly. Costs one transition per
  truncated episode. Treating the step as terminal instead would be wrong too: the step limit
  is not part of the MDP (time is not in the state), so the value there is not 0.
* Terminal steps are kept with ``discount = 0`` (s_{t+1} is then the next episode's first
  stack: meaningless, but finite and multiplied by 0). A step flagged both terminal and
  truncated (goal reached on the last allowed step) counts as terminal: the episode truly ended
  and no bootstrap is needed.
* As a consistency guard, a non-terminal t whose next frame starts a new episode (first_{t+1})
  is dropped as well (this only happens if the trainer's flags disagree).

``discount`` is 0/1 (1 - terminal); the loss multiplies by gamma. The draw is rejection
sampling over the retained window (``sample``): its cost depends on the batch, not on the
capacity (an exact cumulative-sum draw read the whole [capacity, N] mask on every update).

Reward data D_R (Eq. 7 / Eq. 11): which reward goes with which state
---------------------------------------------------------------------
SF-RL pairs r_t with the state it was received in, s_{t+1} (reward on arrival; sfjax.agent.
trainer says why): the +1 of a goal step belongs to the goal state, whose frame the auto-reset
never writes here (sfjax.mazes.wrappers.AutoReset renders one frame per step, the new episode's).
``GoalFrames`` keeps those frames, and ``update.with_arrival`` rebuilds s_{t+1} of a ``sample``
batch from them, so D_R is a transition batch's arrival states (truncated steps excluded, as in
D_T); ``sample_goal_arrivals`` draws the retained goal arrivals alone.

Per-task data for sequential transfer (Eq. 10 / 11)
----------------------------------------------------
The task axis holds K_max = ``num_tasks`` slots. ``start_task(buffer, k)`` points ``add`` at slot
k and empties it (count = 0); the other slots are frozen and stay sampleable. ``sample`` takes
a (traced or Python) ``task`` index -- switching tasks does not retrace -- and
``sample_all_tasks`` vmaps over all K slots, returning [K, B, ...] batches with a ``valid`` mask
(False for slots holding no valid data), for the sums over i <= k (D^i_T) and i < k (D^i_R). Memory grows as K_max x capacity; size
``capacity`` with :func:`memory_bytes` / ``budget_bytes``.
"""

from __future__ import annotations

import math
import warnings
from typing import Optional, Sequence, Union

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

STACK = 4  # frames per state (paper Sec. 5: "the 4 most recently obtained observations")
_FRAME_DTYPES = (np.dtype(np.uint8), np.dtype(np.float16), np.dtype(np.float32))
# action int32 + reward float32 + terminal/truncated/first bool
_AUX_BYTES_PER_TRANSITION = 4 + 4 + 3


class ReplayMemoryError(ValueError):
    """The requested replay configuration does not fit the given memory budget."""


@struct.dataclass
class ReplayBuffer:
    frames: jax.Array  # [K, cap, N, H, W, C]
    actions: jax.Array  # [K, cap, N] int32
    rewards: jax.Array  # [K, cap, N] float32
    terminals: jax.Array  # [K, cap, N] bool
    truncations: jax.Array  # [K, cap, N] bool
    firsts: jax.Array  # [K, cap, N] bool
    counts: jax.Array  # [K] int32
    task: jax.Array  # [] int32

    @property
    def num_tasks(self) -> int:
        return self.frames.shape[0]

    @property
    def capacity(self) -> int:
        return self.frames.shape[1]

    @property
    def num_envs(self) -> int:
        return self.frames.shape[2]

    @property
    def frame_shape(self) -> tuple:
        return tuple(self.frames.shape[3:])


@struct.dataclass
class Transition:
    obs: jax.Array  # [B, H, W, 4C] s_t, storage dtype
    action: jax.Array  # [B] int32
    reward: jax.Array  # [B] float32, r_t
    discount: jax.Array  # [B] float32, 0 at terminal steps else 1 (gamma not applied)
    next_obs: jax.Array  # [B, H, W, 4C] s_{t+1} (meaningless where terminal)
    terminal: jax.Array  # [B] bool
    valid: jax.Array  # [B] bool, False where ``sample`` found no valid transition to put (rare)
    task: jax.Array  # [B] int32
    time: jax.Array  # [B] int32, absolute step t within the task
    env: jax.Array  # [B] int32


@struct.dataclass
class RewardBatch:
    obs: jax.Array  # [B, H, W, 4C] the state the reward was received in, s_{t+1} (see module docstring)
    reward: jax.Array  # [B] float32, r_t
    valid: jax.Array  # [B] bool
    task: jax.Array  # [B] int32
    time: jax.Array  # [B] int32
    env: jax.Array  # [B] int32


# ----------------------------------------------------------------------------- memory helpers


def bytes_per_transition(frame_shape: Sequence[int], frame_dtype=jnp.uint8) -> int:
    """Bytes stored per (env, step): one frame plus action, reward and three flags."""
    return int(math.prod(frame_shape)) * np.dtype(frame_dtype).itemsize + _AUX_BYTES_PER_TRANSITION


def memory_bytes(
    capacity: int,
    num_envs: int,
    frame_shape: Sequence[int],
    frame_dtype=jnp.uint8,
    num_tasks: int = 1,
) -> int:
    """Total device bytes of a buffer with this configuration (all task slots)."""
    per = bytes_per_transition(frame_shape, frame_dtype)
    return num_tasks * capacity * num_envs * per + 4 * num_tasks + 4


def buffer_bytes(buffer: ReplayBuffer) -> int:
    """Actual bytes held by an existing buffer's arrays."""
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(buffer)))


def max_capacity(
    budget_bytes: int,
    num_envs: int,
    frame_shape: Sequence[int],
    frame_dtype=jnp.uint8,
    num_tasks: int = 1,
) -> int:
    """Largest capacity per env (steps) that fits ``budget_bytes``."""
    per_step = num_tasks * num_envs * bytes_per_transition(frame_shape, frame_dtype)
    return max(0, (int(budget_bytes) - 4 * num_tasks - 4) // per_step)


def device_free_bytes(device: Optional[jax.Device] = None) -> Optional[int]:
    """Free memory of ``device`` (default: first local device), or None if unknown (e.g. CPU)."""
    device = device or jax.local_devices()[0]
    stats = device.memory_stats()
    if not stats or "bytes_limit" not in stats:
        return None
    return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))


def check_budget(
    capacity: int,
    num_envs: int,
    frame_shape: Sequence[int],
    frame_dtype=jnp.uint8,
    num_tasks: int = 1,
    budget_bytes: Union[int, str, None] = None,
) -> int:
    """Returns the buffer's bytes; raises :class:`ReplayMemoryError` if above ``budget_bytes``.

    ``budget_bytes="device"`` uses the free memory of the first local device (skipped with a
    warning where the backend reports none, e.g. CPU). Warns when above 90% of the budget.
    """
    need = memory_bytes(capacity, num_envs, frame_shape, frame_dtype, num_tasks)
    if budget_bytes is None:
        return need
    if isinstance(budget_bytes, str):
        if budget_bytes != "device":
            raise ValueError(f"budget_bytes must be an int, None or 'device', got {budget_bytes!r}")
        budget_bytes = device_free_bytes()
        if budget_bytes is None:
            warnings.warn("replay: device reports no memory stats; budget check skipped")
            return need
    cfg = (
        f"capacity={capacity} x num_envs={num_envs} x num_tasks={num_tasks} x "
        f"{bytes_per_transition(frame_shape, frame_dtype)} B/transition "
        f"(frame {tuple(frame_shape)} {np.dtype(frame_dtype).name})"
    )
    if need > budget_bytes:
        fit = max_capacity(budget_bytes, num_envs, frame_shape, frame_dtype, num_tasks)
        raise ReplayMemoryError(
            f"replay needs {need / 2**20:.1f} MiB ({cfg}) but the budget is "
            f"{budget_bytes / 2**20:.1f} MiB; the largest capacity per env that fits is {fit}"
        )
    if need > 0.9 * budget_bytes:
        warnings.warn(
            f"replay uses {need / 2**20:.1f} MiB, over 90% of the {budget_bytes / 2**20:.1f} MiB budget ({cfg})"
        )
    return need


# ----------------------------------------------------------------------------- construction


def init(
    capacity: int,
    num_envs: int,
    frame_shape: Sequence[int],
    frame_dtype=jnp.uint8,
    num_tasks: int = 1,
    budget_bytes: Union[int, str, None] = None,
) -> ReplayBuffer:
    """An empty buffer writing to task slot 0.

    capacity: steps kept per env and per task (the ring length); >= 5 so that a transition
      (which reads 5 consecutive steps) survives the wrap.
    frame_shape: (H, W, C) of ONE frame (not the 4-frame stack).
    frame_dtype: uint8 (grayscale / RGB) or float16 / float32 (depth); frames are cast to it.
    num_tasks: K_max task slots for sequential transfer.
    budget_bytes: optional int / 'device'; raises ReplayMemoryError if the buffer won't fit.
    """
    frame_shape = tuple(int(s) for s in frame_shape)
    dtype = np.dtype(frame_dtype)
    if len(frame_shape) != 3:
        raise ValueError(f"frame_shape must be (H, W, C) of one frame, got {frame_shape}")
    if dtype not in _FRAME_DTYPES:
        raise ValueError(f"frame_dtype must be uint8, float16 or float32, got {dtype}")
    if capacity < STACK + 1:
        raise ValueError(f"capacity must be >= {STACK + 1} steps per env, got {capacity}")
    if num_envs < 1 or num_tasks < 1:
        raise ValueError(f"num_envs and num_tasks must be >= 1, got {num_envs}, {num_tasks}")
    check_budget(capacity, num_envs, frame_shape, dtype, num_tasks, budget_bytes)
    lead = (num_tasks, capacity, num_envs)
    return ReplayBuffer(
        frames=jnp.zeros(lead + frame_shape, dtype),
        actions=jnp.zeros(lead, jnp.int32),
        rewards=jnp.zeros(lead, jnp.float32),
        terminals=jnp.zeros(lead, jnp.bool_),
        truncations=jnp.zeros(lead, jnp.bool_),
        firsts=jnp.zeros(lead, jnp.bool_),
        counts=jnp.zeros((num_tasks,), jnp.int32),
        task=jnp.zeros((), jnp.int32),
    )


def start_task(buffer: ReplayBuffer, task) -> ReplayBuffer:
    """Points ``add`` at task slot ``task`` and empties that slot; other slots stay frozen."""
    task = jnp.asarray(task, jnp.int32)
    return buffer.replace(counts=buffer.counts.at[task].set(0), task=task)


# ----------------------------------------------------------------------------- goal frames


@struct.dataclass
class GoalFrames:
    """The frame a terminal step arrived at, which the auto-reset never stores in the replay.

    After step t of env n the replay's frame at t+1 is s_{t+1}'s newest frame, except where step t
    ended its episode at the goal: there the env reset and slot t+1 holds the next episode's first
    frame. Reward-on-arrival SF-RL needs the true arrival frame, so terminal steps write theirs
    here: a per-env ring of G frames (a fraction of the replay's capacity: episodes are longer than
    one step), found through ``ptr`` at the replay slot of step t and checked by ``time`` (a frame
    overwritten by G later terminal steps of the same env no longer matches, and its transition
    is dropped from the batch instead of getting a wrong frame). So every frame is stored once.

    frames [K, G, N, H, W, C]; time [K, G, N] int32 (absolute step t written there, -1 empty);
    ptr [K, cap, N] int32 (ring index of the step at that replay slot); counts [K, N] int32.
    """

    frames: jax.Array
    time: jax.Array
    ptr: jax.Array
    counts: jax.Array

    @property
    def ring(self) -> int:
        return self.frames.shape[1]


def goal_init(buffer: ReplayBuffer, ring: int) -> GoalFrames:
    """An empty goal-frame store beside ``buffer`` with ``ring`` frames per task and env."""
    k, cap, n = buffer.num_tasks, buffer.capacity, buffer.num_envs
    ring = max(1, int(ring))
    return GoalFrames(
        frames=jnp.zeros((k, ring, n) + buffer.frame_shape, buffer.frames.dtype),
        time=jnp.full((k, ring, n), -1, jnp.int32),
        ptr=jnp.zeros((k, cap, n), jnp.int32),
        counts=jnp.zeros((k, n), jnp.int32),
    )


def goal_add(goal: GoalFrames, buffer: ReplayBuffer, frame: jax.Array, terminal: jax.Array) -> GoalFrames:
    """Record the arrival frames [N, H, W, C] of the envs whose step t ended at the goal.

    Call with the buffer *before* ``add`` of step t (its count is t)."""
    k = buffer.task
    t = buffer.counts[k]
    slot = jnp.mod(t, buffer.capacity)
    envs = jnp.arange(buffer.num_envs)
    g = jnp.mod(goal.counts[k], goal.ring)  # [N] the ring index each env would write
    old = goal.frames[k, g, envs]
    frames = goal.frames.at[k, g, envs].set(
        jnp.where(terminal.reshape((-1,) + (1,) * (frame.ndim - 1)), frame.astype(old.dtype), old)
    )
    time = goal.time.at[k, g, envs].set(jnp.where(terminal, t, goal.time[k, g, envs]))
    ptr = goal.ptr.at[k, slot].set(g)
    counts = goal.counts.at[k].add(terminal.astype(jnp.int32))
    return GoalFrames(frames=frames, time=time, ptr=ptr, counts=counts)


def goal_start_task(goal: GoalFrames, task) -> GoalFrames:
    """Empty task slot ``task`` (as ``start_task`` does for the replay)."""
    task = jnp.asarray(task, jnp.int32)
    return goal.replace(time=goal.time.at[task].set(-1), counts=goal.counts.at[task].set(0))


def goal_lookup(goal: GoalFrames, task, time, env):
    """(arrival frames [B, H, W, C], found [B]) for terminal steps (task, time, env)."""
    g = goal.ptr[task, jnp.mod(time, goal.ptr.shape[1]), env]  # ptr has the replay's capacity
    return goal.frames[task, g, env], goal.time[task, g, env] == time


# ----------------------------------------------------------------------------- writing


def add(
    buffer: ReplayBuffer,
    frame: jax.Array,
    action: jax.Array,
    reward: jax.Array,
    terminal: jax.Array,
    truncated: jax.Array,
    first: jax.Array,
) -> ReplayBuffer:
    """Writes one lock-step env step of all N envs into the current task slot.

    frame [N, H, W, C]: the newest frame of obs_t (obs_t[..., -C:]); action [N]: a_t;
    reward [N]: r_t after a_t; terminal [N]: episode ended at the goal after a_t;
    truncated [N]: episode hit its step limit after a_t; first [N]: frame is an episode's first.
    """
    n = buffer.num_envs
    chex.assert_shape(frame, (n,) + buffer.frame_shape)
    chex.assert_shape([action, reward, terminal, truncated, first], (n,))
    k = buffer.task
    p = jnp.mod(buffer.counts[k], buffer.capacity).astype(jnp.int32)

    def put(arr, val):
        val = jnp.asarray(val).astype(arr.dtype)[None, None]
        return jax.lax.dynamic_update_slice(arr, val, (k, p) + (0,) * (arr.ndim - 2))

    return buffer.replace(
        frames=put(buffer.frames, frame),
        actions=put(buffer.actions, action),
        rewards=put(buffer.rewards, reward),
        terminals=put(buffer.terminals, terminal),
        truncations=put(buffer.truncations, truncated),
        firsts=put(buffer.firsts, first),
        counts=buffer.counts.at[k].add(1),
    )


# ----------------------------------------------------------------------------- indexing


def _slot_times(count, capacity):
    """Absolute step held by each slot (negative: never written since start_task)."""
    p = jnp.arange(capacity, dtype=jnp.int32)
    return count - 1 - jnp.mod(count - 1 - p, capacity)


def _lowest_time(count, capacity):
    """Smallest t whose 4-frame stack is guaranteed not to read an overwritten step."""
    return jnp.where(count > capacity, count - capacity + (STACK - 1), 0)


def _flags_ok(buffer: ReplayBuffer, task, t, env) -> jax.Array:
    """The flag rules of a transition at absolute step t (retained, t + 1 written): terminal, or
    neither truncated nor followed by an episode start."""
    cap = buffer.capacity
    slot = jnp.mod(t, cap)
    return buffer.terminals[task, slot, env] | (
        ~buffer.truncations[task, slot, env] & ~buffer.firsts[task, jnp.mod(t + 1, cap), env]
    )


def _transition_mask(buffer: ReplayBuffer, task) -> jax.Array:
    """[cap, N] bool: slots whose transition (s_t, a_t, r_t, s_{t+1}) may be sampled."""
    cap = buffer.capacity
    count = buffer.counts[task]
    t = _slot_times(count, cap)
    in_range = (t >= _lowest_time(count, cap)) & (t <= count - 2)
    envs = jnp.arange(buffer.num_envs)
    return in_range[:, None] & _flags_ok(buffer, task, t[:, None], envs[None, :])


def _stack_times(firsts_k, t, env, capacity):
    """[B, 4] absolute steps (oldest first) of the stack ending at t, clamped at episode start."""
    d = jnp.full(t.shape, STACK - 1, jnp.int32)  # steps back to the episode's first frame (<=3)
    for back in range(STACK - 1, -1, -1):
        u = t - back
        is_start = (u <= 0) | firsts_k[jnp.mod(u, capacity), env]
        d = jnp.where(is_start, back, d)
    backs = jnp.arange(STACK - 1, -1, -1, dtype=jnp.int32)  # 3, 2, 1, 0
    return t[:, None] - jnp.minimum(backs[None, :], d[:, None])


def _gather_stacks(frames, task, times, env, capacity):
    """frames[task, times % cap, env] -> [B, H, W, S*C] for times [B, S] (oldest first)."""
    x = frames[task, jnp.mod(times, capacity), env[:, None]]  # [B, S, H, W, C]
    b, s, h, w, c = x.shape
    return jnp.moveaxis(x, 1, 3).reshape(b, h, w, s * c)


def _task_index(buffer, task):
    return buffer.task if task is None else jnp.asarray(task, jnp.int32)


def num_transitions(buffer: ReplayBuffer, task=None) -> jax.Array:
    """Number of valid (t, env) transitions in a task slot (default: current)."""
    return _transition_mask(buffer, _task_index(buffer, task)).sum()


# ----------------------------------------------------------------------------- sampling


CANDIDATES = 4  # proposals per sampled transition (``sample``'s rejection sampling)


def sample(buffer: ReplayBuffer, rng: jax.Array, batch_size: int, task=None) -> Transition:
    """Uniform batch of valid transitions of one task slot (default: the current one).

    ``batch_size`` must be static under jit. ``task``: None (current slot) or an int32 index;
    under jit pass it the same way every call (e.g. always ``jnp.int32(i)`` or ``buffer.task``):
    None, a Python int (weakly typed) and an int32 array are three different traces.

    Rejection sampling, so the cost does not grow with the capacity: ``CANDIDATES x batch_size``
    (t, env) proposals uniform over the retained window, the first ``batch_size`` valid ones in
    draw order kept (i.i.d. uniform over the valid transitions). In the trainer's streams the
    invalid steps inside the window are the truncated ones (one per episode cut by the step
    limit), so a shortfall needs more than 3/4 of the proposals to be truncated steps; entries
    it leaves unfilled, and every entry of a slot with no valid transition, have ``valid`` False
    (every loss masks them).
    """
    task = _task_index(buffer, task)
    cap, n_envs = buffer.capacity, buffer.num_envs
    count = buffer.counts[task]
    lo = _lowest_time(count, cap)
    span = jnp.maximum(count - 1 - lo, 0)  # t in [lo, count - 2]: s_{t+1} written, s_t intact
    idx = jax.random.randint(rng, (CANDIDATES * batch_size,), 0, jnp.maximum(span * n_envs, 1))
    t, env = lo + idx // n_envs, idx % n_envs
    ok = (span > 0) & _flags_ok(buffer, task, t, env)
    keep = jnp.argsort(~ok, stable=True)[:batch_size]  # the first batch_size valid proposals
    return transitions_at(buffer, task, t[keep], env[keep], ok[keep])


def transitions_at(buffer: ReplayBuffer, task, t: jax.Array, env: jax.Array, valid: jax.Array) -> Transition:
    """The transitions (s_t, a_t, r_t, s_{t+1}) of steps t [B] of envs env [B] in slot ``task``
    (``sample``'s gather; the caller vouches for t: retained, s_{t+1} written, ``valid``)."""
    cap = buffer.capacity
    batch_size = t.shape[0]
    slot = jnp.mod(t, cap)
    firsts_k = buffer.firsts[task]
    times = jnp.concatenate([_stack_times(firsts_k, t, env, cap), _stack_times(firsts_k, t + 1, env, cap)], axis=1)
    stacks = _gather_stacks(buffer.frames, task, times, env, cap)
    obs, next_obs = jnp.split(stacks, 2, axis=-1)
    terminal = buffer.terminals[task, slot, env]
    return Transition(
        obs=obs,
        action=buffer.actions[task, slot, env],
        reward=buffer.rewards[task, slot, env],
        discount=1.0 - terminal.astype(jnp.float32),
        next_obs=next_obs,
        terminal=terminal,
        valid=valid,
        task=jnp.broadcast_to(task, (batch_size,)),
        time=t,
        env=env,
    )


def _goal_draw(buffer: ReplayBuffer, goal: GoalFrames, rng: jax.Array, batch_size: int, task):
    """(task, ring index g [B], env [B], step t [B], any [B]) of a uniform draw over the retained
    goal arrivals of slot ``task`` (``sample_goal_arrivals``)."""
    task = _task_index(buffer, task)
    n_envs = buffer.num_envs
    count = buffer.counts[task]
    times = goal.time[task]  # [G, N], -1 where empty
    kept = (times >= _lowest_time(count, buffer.capacity)) & (times >= 0) & (times <= count - 1)
    cum = jnp.cumsum(kept.reshape(-1).astype(jnp.int32))
    total = cum[-1]
    u = jax.random.randint(rng, (batch_size,), 0, jnp.maximum(total, 1))
    idx = jnp.minimum(jnp.searchsorted(cum, u, side="right"), cum.shape[0] - 1)  # the (u+1)-th kept entry
    g, env = idx // n_envs, idx % n_envs
    return task, g, env, times[g, env], jnp.broadcast_to(total > 0, (batch_size,))


def sample_goal_arrivals(
    buffer: ReplayBuffer, goal: GoalFrames, rng: jax.Array, batch_size: int, task=None
) -> RewardBatch:
    """Uniform batch of the retained goal arrivals (s_{t+1}, r_t) of one task slot (default:
    current): the steps t that ended an episode at the goal, s_{t+1} as the env rendered it
    (s_t's last three frames + the goal frame kept in ``goal``), r_t their reward (+1, or
    +0.04 where the goal step also collided). ``agent.goal_samples`` adds such a batch to SF-RL's
    D_R (update.py): uniform D_R holds a goal state about once per 2,000 steps on Map4.

    Exact: every ring entry of ``goal`` whose step the replay still retains (t >= the lowest
    intact stack) is equally likely, found through a cumulative count over the ring's G x N
    entries (no rejection: entries are few, so proposals would mostly miss). ``valid`` is False
    throughout while the slot holds none.
    """
    tr = sample_goal_transitions(buffer, goal, rng, batch_size, task)
    return RewardBatch(obs=tr.next_obs, reward=tr.reward, valid=tr.valid, task=tr.task, time=tr.time, env=tr.env)


def sample_goal_transitions(
    buffer: ReplayBuffer, goal: GoalFrames, rng: jax.Array, batch_size: int, task=None
) -> Transition:
    """The transitions (s_t, a_t, r_t, s_{t+1}) of ``sample_goal_arrivals``' draw: terminal
    (discount 0), s_{t+1} the arrival stack. ``agent.goal_transitions`` adds such a batch to
    SF-RL's D_T (Eq. 6's TD targets at the goal)."""
    task, g, env, t, ok = _goal_draw(buffer, goal, rng, batch_size, task)
    tr = transitions_at(buffer, task, t, env, ok)
    frame = goal.frames[task, g, env].astype(tr.obs.dtype)
    c = frame.shape[-1]
    return tr.replace(next_obs=jnp.concatenate([tr.obs[..., c:], frame], axis=-1))


def sample_all_tasks(buffer: ReplayBuffer, rng: jax.Array, batch_size: int) -> Transition:
    """``sample`` from every task slot: fields [K, B, ...]; mask empty slots with ``valid``."""
    keys = jax.random.split(rng, buffer.num_tasks)
    ids = jnp.arange(buffer.num_tasks, dtype=jnp.int32)
    return jax.vmap(lambda key, i: sample(buffer, key, batch_size, i))(keys, ids)


__all__ = [
    "STACK",
    "ReplayBuffer",
    "ReplayMemoryError",
    "RewardBatch",
    "Transition",
    "add",
    "buffer_bytes",
    "bytes_per_transition",
    "check_budget",
    "device_free_bytes",
    "init",
    "max_capacity",
    "memory_bytes",
    "num_transitions",
    "sample",
    "sample_all_tasks",
    "sample_goal_arrivals",
    "sample_goal_transitions",
    "start_task",
    "transitions_at",
]
