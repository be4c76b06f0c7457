"""Tests for sfjax.agent.replay on a synthetic stream whose frames encode (task, env, time)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfjax.agent import replay

N, H, W, C = 3, 8, 8, 1
CAP = 20
T = 70
B = 2048

# Per-env episode patterns (length, how it ends), cycled: lengths 1..12, terminal, truncated,
# both flags at once, and episodes of length 1.
PATTERNS = [
    [(5, "term"), (1, "trunc"), (3, "term"), (8, "trunc"), (2, "both"), (6, "term")],
    [(1, "term"), (4, "trunc"), (7, "term"), (2, "trunc"), (9, "term")],
    [(12, "trunc"), (3, "term"), (1, "term"), (5, "trunc"), (2, "term")],
]


def make_stream(num_steps=T, task_id=0, dtype=np.uint8):
    first = np.zeros((num_steps, N), bool)
    term = np.zeros((num_steps, N), bool)
    trunc = np.zeros((num_steps, N), bool)
    for n in range(N):
        t, i = 0, 0
        while t < num_steps:
            length, end = PATTERNS[n][i % len(PATTERNS[n])]
            i += 1
            first[t, n] = True
            last = t + length - 1
            if last < num_steps:
                term[last, n] = end in ("term", "both")
                trunc[last, n] = end in ("trunc", "both")
            t += length
    tt, nn = np.meshgrid(np.arange(num_steps), np.arange(N), indexing="ij")
    pix = np.arange(H * W).reshape(H, W)
    frames = (nn[..., None, None] * 31 + tt[..., None, None] * 7 + pix + 50 * task_id) % 251
    frames[:, :, 0, 0] = nn
    frames[:, :, 0, 1] = tt % 256
    frames[:, :, 0, 2] = tt // 256
    frames[:, :, 0, 3] = task_id
    frames = frames[..., None].astype(dtype)  # [T, N, H, W, 1]
    action = ((3 * nn + tt) % 4).astype(np.int32)
    reward = (1000.0 * nn + tt + 10000.0 * task_id).astype(np.float32)
    return dict(frame=frames, action=action, reward=reward, terminal=term, truncated=trunc, first=first)


def ref_stack_times(s, t, n):
    """Oldest-first steps of the stack ending at t (episode start repeated), brute force."""
    start = 0
    for u in range(t, -1, -1):
        if s["first"][u, n]:
            start = u
            break
    return [max(t - 3 + j, start) for j in range(4)]


def ref_stack(s, t, n):
    return np.concatenate([s["frame"][u, n] for u in ref_stack_times(s, t, n)], axis=-1)


def oldest_retained(count):
    return max(0, count - CAP)


def ref_valid_transitions(s, count):
    lo = count - CAP + 3 if count > CAP else 0
    out = set()
    for t in range(lo, count - 1):
        for n in range(N):
            if s["terminal"][t, n] or not (s["truncated"][t, n] or s["first"][t + 1, n]):
                out.add((t, n))
    return out


def jitted():
    """Fresh jitted API, each wrapped to fail if it is traced more than once."""
    mt = chex.assert_max_traces
    return dict(
        add=jax.jit(mt(replay.add, n=1), donate_argnums=0),
        sample=jax.jit(mt(replay.sample, n=1), static_argnums=2),
        start=jax.jit(mt(replay.start_task, n=1)),
        all=jax.jit(mt(replay.sample_all_tasks, n=1), static_argnums=2),
    )


K = 3  # every uint8 test uses the same buffer shape, so the shared jitted API compiles once


@pytest.fixture(scope="module")
def fns():
    chex.clear_trace_counter()
    return jitted()


def feed(fns, buf, s, t0, t1):
    for t in range(t0, t1):
        buf = fns["add"](
            buf, *(jnp.asarray(s[k][t]) for k in ("frame", "action", "reward", "terminal", "truncated", "first"))
        )
    return buf


def check_transitions(batch, s, count, task_id=0):
    b = jax.tree_util.tree_map(np.asarray, batch)
    expected = ref_valid_transitions(s, count)
    if not expected:
        assert not b.valid.any()
        return
    assert b.valid.all()
    assert (b.task == task_id).all()
    t, n = b.time.astype(int), b.env.astype(int)
    got = set(zip(t.tolist(), n.tolist()))
    assert got <= expected, sorted(got - expected)
    # Uniform over a small set with many draws: every valid index shows up.
    assert got == expected
    # The pixels of the newest frame agree with the reported index.
    newest = b.obs[..., -C:].astype(int)
    np.testing.assert_array_equal(newest[:, 0, 0, 0], n)
    np.testing.assert_array_equal(newest[:, 0, 1, 0] + 256 * newest[:, 0, 2, 0], t)
    assert (b.obs[:, 0, 3] == task_id).all()
    # Whole stacks equal the brute-force reference built from the true stream (so nothing read
    # was overwritten in the ring); the reference stays inside the retained window.
    ref = {tn: ref_stack(s, *tn) for tn in expected}
    np.testing.assert_array_equal(b.obs, np.stack([ref[tn] for tn in zip(t, n)]))
    assert min(min(ref_stack_times(s, *tn)) for tn in expected) >= oldest_retained(count)
    np.testing.assert_array_equal(b.action, s["action"][t, n])
    np.testing.assert_array_equal(b.reward, s["reward"][t, n])
    term = s["terminal"][t, n]
    np.testing.assert_array_equal(b.terminal, term)
    np.testing.assert_array_equal(b.discount, np.where(term, 0.0, 1.0))
    assert not (s["truncated"][t, n] & ~term).any()  # truncated steps never sampled
    live = ~term
    assert not s["first"][t[live] + 1, n[live]].any()
    ref_next = np.stack([ref_stack(s, tt + 1, nn) for tt, nn in zip(t[live], n[live])])
    np.testing.assert_array_equal(b.next_obs[live], ref_next)
    assert term.any() and live.any() or len(expected) < 4


def test_stacks_next_wraparound_truncation_terminal(fns):
    s = make_stream()
    buf = replay.init(CAP, N, (H, W, C), jnp.uint8, num_tasks=K)
    rng = jax.random.PRNGKey(0)
    prev = 0
    for count in [1, 2, 3, 5, 19, 20, 21, 22, 23, 24, 33, 40, 57, 70]:
        buf = feed(fns, buf, s, prev, count)
        prev = count
        rng, k = jax.random.split(rng)
        check_transitions(fns["sample"](buf, k, B, buf.task), s, count)
        assert int(replay.num_transitions(buf)) == len(ref_valid_transitions(s, count))
    # The stream really exercised the edge cases inside the final window.
    window = slice(70 - CAP, 70)
    assert s["truncated"][window].any() and s["terminal"][window].any()
    assert (s["terminal"] & s["truncated"]).any()


def test_episode_start_repeats_first_frame(fns):
    s = make_stream()
    buf = feed(fns, replay.init(CAP, N, (H, W, C), num_tasks=K), s, 0, 12)
    b = jax.tree_util.tree_map(np.asarray, fns["sample"](buf, jax.random.PRNGKey(1), B, buf.task))
    seen = 0
    for i in range(B):
        t, n = int(b.time[i]), int(b.env[i])
        if s["first"][t, n]:  # 4 copies of the first frame
            blocks = [b.obs[i, ..., j] for j in range(4)]
            for blk in blocks:
                np.testing.assert_array_equal(blk, s["frame"][t, n, ..., 0])
            seen += 1
    assert seen > 0
    # env 1, t=1: episode 2 starts at t=1 (episode 1 has length 1, terminal) -> [1,1,1,1];
    # t=2 -> [1,1,1,2]; env 0 t=2 -> [0,0,1,2].
    assert ref_stack_times(s, 2, 1) == [1, 1, 1, 2]
    assert ref_stack_times(s, 2, 0) == [0, 0, 1, 2]


def test_per_task_buffers_are_separate_and_frozen(fns):
    s0, s1 = make_stream(30, task_id=0), make_stream(47, task_id=1)
    buf = replay.init(CAP, N, (H, W, C), num_tasks=K)
    buf = feed(fns, buf, s0, 0, 30)
    before = jax.tree_util.tree_map(np.array, buf)
    buf = fns["start"](buf, jnp.int32(1))
    assert int(buf.task) == 1
    # Task 1 wraps its ring twice; task 0 must be untouched.
    buf = feed(fns, buf, s1, 0, 47)
    after = jax.tree_util.tree_map(np.asarray, buf)
    np.testing.assert_array_equal(after.frames[0], before.frames[0])
    np.testing.assert_array_equal(after.rewards[0], before.rewards[0])
    k0, k1, k2, _, k4 = jax.random.split(jax.random.PRNGKey(3), 5)
    check_transitions(fns["sample"](buf, k0, B, jnp.int32(0)), s0, 30, task_id=0)
    check_transitions(fns["sample"](buf, k1, B, jnp.int32(1)), s1, 47, task_id=1)
    default = jax.jit(replay.sample, static_argnums=2)(buf, k1, B)  # task=None: current slot
    check_transitions(default, s1, 47, task_id=1)
    assert not np.asarray(fns["sample"](buf, k2, B, jnp.int32(2)).valid).any()  # empty slot

    allb = jax.tree_util.tree_map(np.asarray, fns["all"](buf, k4, 64))
    assert allb.obs.shape == (3, 64, H, W, 4 * C)
    np.testing.assert_array_equal(allb.valid.all(axis=1), [True, True, False])
    np.testing.assert_array_equal(allb.obs[0, :, 0, 3], 0)
    np.testing.assert_array_equal(allb.obs[1, :, 0, 3], 1)
    for i in range(64):
        t, n = int(allb.time[0, i]), int(allb.env[0, i])
        np.testing.assert_array_equal(allb.obs[0, i], ref_stack(s0, t, n))

    # Restarting task slot 0 empties it (its old data is dropped), task 1 stays intact.
    buf = fns["start"](buf, jnp.int32(0))
    assert not np.asarray(fns["sample"](buf, k0, B, jnp.int32(0)).valid).any()
    check_transitions(fns["sample"](buf, k1, B, jnp.int32(1)), s1, 47, task_id=1)


def test_no_retrace_across_many_calls(fns):
    s = make_stream()
    buf = replay.init(CAP, N, (H, W, C), num_tasks=K)
    rng = jax.random.PRNGKey(4)
    for count in range(1, 45):
        buf = feed(fns, buf, s, count - 1, count)
        rng, k = jax.random.split(rng)
        fns["sample"](buf, k, B, jnp.int32(count % 2))
        if count == 25:
            buf = fns["start"](buf, jnp.int32(1))
    # chex raises inside the wrapped functions on a second trace; reaching here is the test.


def test_float32_frames_and_vmap_over_buffers():
    fns = jitted()  # float32 storage: its own traces
    s = make_stream(26, dtype=np.float32)
    buf = feed(fns, replay.init(CAP, N, (H, W, C), jnp.float32), s, 0, 26)
    b = fns["sample"](buf, jax.random.PRNGKey(5), B)
    assert b.obs.dtype == jnp.float32
    check_transitions(b, s, 26)

    # float16 storage (the trainer's default for depth): the same transitions, depth rounded
    chex.clear_trace_counter()  # float16 storage: its own traces
    fns16 = jitted()
    buf16 = feed(fns16, replay.init(CAP, N, (H, W, C), jnp.float16), s, 0, 26)
    b16 = fns16["sample"](buf16, jax.random.PRNGKey(5), B)
    assert b16.obs.dtype == jnp.float16
    np.testing.assert_array_equal(np.asarray(b16.time), np.asarray(b.time))
    np.testing.assert_allclose(np.asarray(b16.obs, np.float32), np.asarray(b.obs), rtol=1e-3)
    assert replay.buffer_bytes(buf16) < replay.buffer_bytes(buf)

    # Two independent buffers (e.g. seeds) under vmap.
    bufs = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), replay.init(CAP, N, (H, W, C)))
    s_u8 = make_stream(8)
    add_v = jax.jit(jax.vmap(replay.add, in_axes=(0,) + (None,) * 6))
    for t in range(8):
        bufs = add_v(
            bufs, *(jnp.asarray(s_u8[k][t]) for k in ("frame", "action", "reward", "terminal", "truncated", "first"))
        )
    keys = jax.random.split(jax.random.PRNGKey(6), 2)
    bv = jax.jit(jax.vmap(lambda bb, kk: replay.sample(bb, kk, 32)))(bufs, keys)
    assert bv.obs.shape == (2, 32, H, W, 4 * C)
    for j in range(2):
        for i in range(32):
            t, n = int(bv.time[j, i]), int(bv.env[j, i])
            np.testing.assert_array_equal(np.asarray(bv.obs[j, i]), ref_stack(s_u8, t, n))


def test_memory_report_and_budget():
    per = replay.bytes_per_transition((64, 64, 1), jnp.uint8)
    assert per == 64 * 64 + 11
    assert replay.memory_bytes(1000, 64, (64, 64, 1), jnp.uint8) == 1000 * 64 * per + 8
    buf = replay.init(CAP, N, (H, W, C), num_tasks=2)
    assert replay.buffer_bytes(buf) == replay.memory_bytes(CAP, N, (H, W, C), jnp.uint8, 2)
    assert replay.bytes_per_transition((64, 64, 1), jnp.float32) == 4 * 4096 + 11
    need = replay.memory_bytes(CAP, N, (H, W, C), jnp.uint8, 2)
    with pytest.raises(replay.ReplayMemoryError, match="largest capacity per env that fits"):
        replay.init(CAP, N, (H, W, C), num_tasks=2, budget_bytes=need - 1)
    replay.init(CAP, N, (H, W, C), num_tasks=2, budget_bytes=2 * need)
    with pytest.warns(UserWarning, match="90%"):
        replay.check_budget(CAP, N, (H, W, C), jnp.uint8, 2, budget_bytes=need + 1)
    fit = replay.max_capacity(10 * 2**20, 64, (64, 64, 1), jnp.uint8, 2)
    assert replay.memory_bytes(fit, 64, (64, 64, 1), jnp.uint8, 2) <= 10 * 2**20
    assert replay.memory_bytes(fit + 1, 64, (64, 64, 1), jnp.uint8, 2) > 10 * 2**20
    with pytest.raises(ValueError):
        replay.init(4, N, (H, W, C))  # too small for a 5-step transition
    with pytest.raises(ValueError):
        replay.init(CAP, N, (H, W, 4 * C, 1))


def test_each_exclusion_rule_alone(fns):
    # Inconsistent flags isolate the two rules that a consistent auto-reset stream ties together:
    # a truncated step is dropped even if the next frame is not marked first, and a non-terminal
    # step followed by a first frame is dropped even if it is not marked truncated.
    s = make_stream(12)
    s["first"][:] = False
    s["first"][0] = True
    s["terminal"][:] = False
    s["truncated"][:] = False
    s["truncated"][4, 0] = True  # no reset after it
    s["first"][7, 1] = True  # reset without a done flag on step 6
    s["terminal"][9, 2] = True  # terminal, next frame not first: still a valid transition
    buf = feed(fns, replay.init(CAP, N, (H, W, C), num_tasks=K), s, 0, 12)
    b = fns["sample"](buf, jax.random.PRNGKey(7), B, buf.task)
    got = set(zip(np.asarray(b.time).tolist(), np.asarray(b.env).tolist()))
    assert (4, 0) not in got and (6, 1) not in got and (9, 2) in got
    assert got == {(t, n) for t in range(11) for n in range(N)} - {(4, 0), (6, 1)}


def test_rejection_sampling_shortfall_is_masked_never_wrong():
    # Every step truncated but one: the 4 x B proposals rarely find the one valid transition, so
    # most entries are unfilled; those are valid=False, and every valid entry is that transition.
    s = make_stream(12)
    s["first"][:] = False
    s["first"][0] = True
    s["terminal"][:] = False
    s["truncated"][:] = True
    s["truncated"][5, 2] = False
    buf = feed(jitted(), replay.init(CAP, N, (H, W, C), num_tasks=1), s, 0, 12)
    assert int(replay.num_transitions(buf)) == 1
    hits = 0
    for i in range(20):
        b = jax.tree_util.tree_map(np.asarray, replay.sample(buf, jax.random.PRNGKey(i), 4))
        assert not b.valid.all()
        got = set(zip(b.time[b.valid].tolist(), b.env[b.valid].tolist()))
        assert got <= {(5, 2)}
        hits += int(b.valid.sum())
    assert 0 < hits < 80  # found sometimes (1 of 33 proposals, 16 per call), never overfilled


@pytest.mark.parametrize("ring,loses", [(CAP, False), (1, True)])
def test_goal_frames_give_the_true_arrival_stack(ring, loses):
    """replay.GoalFrames + update.with_arrival: s_{t+1} of a goal step ends with the frame the env
    arrived at (kept only for terminal steps), every other next stack is the replay's own; with a
    ring too short for an env's goal steps the overwritten ones are dropped, never mislabelled."""
    from sfjax.agent import update as U

    steps = 40
    s = make_stream(steps)
    arrival = (200 + s["frame"] % 50).astype(np.uint8)  # a distinct arrival frame per (t, env)
    buf = replay.init(CAP, N, (H, W, C))
    goal = replay.goal_init(buf, ring)
    for t in range(steps):
        goal = replay.goal_add(goal, buf, jnp.asarray(arrival[t]), jnp.asarray(s["terminal"][t]))
        buf = replay.add(
            buf, *(jnp.asarray(s[k][t]) for k in ("frame", "action", "reward", "terminal", "truncated", "first"))
        )
    assert goal.frames.shape == (1, ring, N, H, W, C)
    out = jax.tree_util.tree_map(np.asarray, U.with_arrival(replay.sample(buf, jax.random.PRNGKey(3), 512), goal))
    lost = terminal = 0
    for i in range(512):
        t, n = int(out.time[i]), int(out.env[i])
        if s["terminal"][t, n]:
            terminal += 1
            if not out.valid[i]:
                lost += 1
                continue
            want = np.concatenate([ref_stack(s, t, n)[..., C:], arrival[t, n]], axis=-1)
        else:
            assert out.valid[i]
            want = ref_stack(s, t + 1, n)
        np.testing.assert_array_equal(out.next_obs[i], want)
    assert terminal > 0 and (lost > 0) == loses
    # a new task slot starts empty
    assert (np.asarray(replay.goal_start_task(goal, 0).time[0]) == -1).all()


@pytest.mark.parametrize("ring", [CAP, 2])
def test_goal_arrivals_are_uniform_over_the_retained_goal_steps(ring):
    """replay.sample_goal_arrivals (agent.goal_samples): every goal step whose stack the replay
    still holds and whose arrival frame the ring still keeps, and no other, comes up; each as
    (s_t's last three frames + its arrival frame, r_t); an empty slot gives only invalid rows."""
    steps = 50  # > CAP: the window has moved past the first goal steps
    s = make_stream(steps)
    arrival = (200 + s["frame"] % 50).astype(np.uint8)
    buf = replay.init(CAP, N, (H, W, C))
    goal = replay.goal_init(buf, ring)
    draw = jax.jit(replay.sample_goal_arrivals, static_argnums=3)
    empty = jax.tree_util.tree_map(np.asarray, draw(buf, goal, jax.random.PRNGKey(0), 8))
    assert not empty.valid.any()
    for t in range(steps):
        goal = replay.goal_add(goal, buf, jnp.asarray(arrival[t]), jnp.asarray(s["terminal"][t]))
        buf = replay.add(
            buf, *(jnp.asarray(s[k][t]) for k in ("frame", "action", "reward", "terminal", "truncated", "first"))
        )
    lo = steps - CAP + 3
    expected = set()
    for n in range(N):
        goal_steps = [t for t in range(steps) if s["terminal"][t, n]][-ring:]  # the ring's newest
        expected |= {(t, n) for t in goal_steps if t >= lo}
    assert len(expected) >= 3
    b = jax.tree_util.tree_map(np.asarray, draw(buf, goal, jax.random.PRNGKey(1), 1024))
    assert b.valid.all() and (b.task == 0).all()
    got = list(zip(b.time.tolist(), b.env.tolist()))
    assert set(got) == expected  # 1024 draws over a handful: all of them, nothing else
    counts = np.array([got.count(tn) for tn in sorted(expected)])
    assert counts.min() > 0.5 * 1024 / len(expected)  # roughly uniform (a loose bound: no flake)
    for i in range(0, 1024, 37):
        t, n = got[i]
        want = np.concatenate([ref_stack(s, t, n)[..., C:], arrival[t, n]], axis=-1)
        np.testing.assert_array_equal(b.obs[i], want)
        assert b.reward[i] == s["reward"][t, n]
    # the same draw as whole transitions (agent.goal_transitions): s_t, a_t, terminal, the arrival
    tr = jax.tree_util.tree_map(
        np.asarray, jax.jit(replay.sample_goal_transitions, static_argnums=3)(buf, goal, jax.random.PRNGKey(1), 1024)
    )
    np.testing.assert_array_equal(tr.time, b.time)
    np.testing.assert_array_equal(tr.next_obs, b.obs)
    assert tr.terminal.all() and (tr.discount == 0).all() and tr.valid.all()
    for i in range(0, 1024, 37):
        t, n = got[i]
        np.testing.assert_array_equal(tr.obs[i], ref_stack(s, t, n))
        assert tr.action[i] == s["action"][t, n] and tr.reward[i] == s["reward"][t, n]
