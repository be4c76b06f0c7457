"""The A* baseline: optimal plans, exact cost-to-go, and the jit/vmap-able true-pose policy."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfjax.mazes import astar
from sfjax.mazes.layout import load, parse, registered

SMALL = {
    "corridor": "#####\n#..G#\n#####",
    "room": "#####\n#...#\n#.G.#\n#...#\n#####",
    "u_turn": "#####\n#G..#\n###.#\n#...#\n#####",
    "objects": "######\n#.a..#\n#..b.#\n#c..G#\n######",
    "starts": "#####\n#S.G#\n#.#.#\n#S..#\n#####",
    "open_border": "...\n.G.\n...",  # out-of-grid counts as wall
}


def _layouts():
    out = [(n, load(n)) for n in registered()]
    out += [(n, parse(t, name=n)) for n, t in SMALL.items()]
    return out


LAYOUTS = _layouts()
IDS = [n for n, _ in LAYOUTS]


def _start_states(layout):
    return [(int(r), int(c), h) for r, c in np.argwhere(layout.starts) for h in range(4)]


def _free_states(layout):
    return [(int(r), int(c), h) for r, c in np.argwhere(layout.free) for h in range(4)]


def _pose(layout, state, dx=0.0, dy=0.0, dyaw=0.0):
    r, c, h = state
    x, y = layout.cell_center(r, c)
    return np.array([x + dx, y + dy, h * math.pi / 2 + dyaw], np.float32)


@pytest.mark.parametrize("name,layout", LAYOUTS, ids=IDS)
def test_plan_length_is_optimal_and_reaches_goal(name, layout):
    ctg = astar.bfs_cost_to_go(layout)
    for s in _start_states(layout):
        actions = astar.plan(layout, s)
        assert len(actions) == ctg[s], (name, s)
        state = s
        for a in actions:
            state, collided = astar.transition(layout, state, a)
            assert not collided, (name, s, actions)
        assert state[:2] == layout.goal, (name, s, actions)


@pytest.mark.parametrize("name,layout", LAYOUTS, ids=IDS)
def test_cost_to_go_table(name, layout):
    ctg = astar.bfs_cost_to_go(layout)
    H, W = layout.shape
    assert ctg.dtype == np.int32 and ctg.shape == (H, W, 4)
    gr, gc = layout.goal
    assert (ctg[gr, gc] == 0).all()
    assert (ctg[layout.blocked] == astar.UNREACHABLE).all()
    free = ctg[layout.free]
    assert (free < astar.UNREACHABLE).all()  # parsed layouts are connected
    # Bellman optimality: ctg = min_a 1 + ctg(next) off the goal; the heuristic is admissible.
    for s in _free_states(layout):
        if s[:2] == layout.goal:
            continue
        best = min(1 + ctg[astar.transition(layout, s, a)[0]] for a in astar.ACTIONS)
        assert ctg[s] == best, (name, s)
        assert astar.heuristic(layout, s) <= ctg[s], (name, s)


def test_small_layout_values():
    corridor = parse(SMALL["corridor"])
    ctg = astar.bfs_cost_to_go(corridor)
    # (1,1) facing east: two forwards; facing west: two turns then two forwards.
    assert ctg[1, 1, 0] == 2 and ctg[1, 1, 2] == 4 and ctg[1, 1, 1] == 3 and ctg[1, 1, 3] == 3
    assert astar.plan(corridor, (1, 1, 0)) == [3, 3]
    assert astar.plan(corridor, (1, 3, 1)) == []
    u = parse(SMALL["u_turn"])
    # (3,1) facing east: forward, forward, left, forward, forward, left, forward, forward = 8
    assert astar.bfs_cost_to_go(u)[3, 1, 0] == 8
    with pytest.raises(ValueError):
        astar.plan(u, (0, 0, 0))  # a wall


def test_collision_leaves_state_unchanged():
    layout = parse(SMALL["objects"])
    assert astar.transition(layout, (1, 1, 0), 3) == ((1, 1, 0), True)  # into cube 'a'
    assert astar.transition(layout, (1, 1, 1), 3) == ((1, 1, 1), True)  # into the outer wall
    assert astar.transition(layout, (1, 1, 3), 3) == ((2, 1, 3), False)
    assert astar.transition(layout, (1, 1, 3), 1) == ((1, 1, 0), False)  # left: south -> east
    assert astar.transition(layout, (1, 1, 0), 2) == ((1, 1, 3), False)  # right: east -> south
    open_border = parse(SMALL["open_border"])
    assert astar.transition(open_border, (0, 0, 1), 3) == ((0, 0, 1), True)


def _greedy_rollout(layout, policy, states, noise=None, seed=0):
    """Follow ``policy`` from every state with the grid model; returns steps to the goal (-1: never)."""
    ctg = astar.bfs_cost_to_go(layout)
    T = int(max(ctg[s] for s in states)) + 3
    batched = jax.jit(jax.vmap(policy))
    rng = np.random.default_rng(seed)
    cur = list(states)
    steps = np.full(len(states), -1)
    for t in range(T + 1):
        at_goal = np.array([s[:2] == layout.goal for s in cur])
        steps[(steps < 0) & at_goal] = t
        if at_goal.all():
            break
        d = np.zeros((len(cur), 3), np.float32)
        if noise is not None:
            d = rng.uniform(-1, 1, size=(len(cur), 3)).astype(np.float32) * np.asarray(noise, np.float32)
        poses = np.stack([_pose(layout, s, *d[i]) for i, s in enumerate(cur)])
        acts = np.asarray(batched(jnp.asarray(poses)))
        cur = [s if g else astar.transition(layout, s, int(a))[0] for s, a, g in zip(cur, acts, at_goal)]
    return steps, ctg


@pytest.mark.parametrize("name,layout", LAYOUTS, ids=IDS)
def test_policy_greedy_reaches_goal_in_cost_to_go_steps(name, layout):
    policy = astar.make_policy(layout)
    states = _free_states(layout)
    steps, ctg = _greedy_rollout(layout, policy, states)
    assert (steps == np.array([ctg[s] for s in states])).all(), name


@pytest.mark.parametrize("name", ["map1", "map3", "map5", "objects"])
def test_policy_off_lattice_poses(name):
    layout = load(name) if name in registered() else parse(SMALL[name])
    policy = astar.make_policy(layout)
    table = astar.action_table(layout)
    states = _free_states(layout)
    # Every corner of the +-0.2 m, +-10 deg box discretises to the same state: same action.
    d = 0.2 - 1e-4
    box = [(dx, dy, dyaw) for dx in (-d, d) for dy in (-d, d) for dyaw in (-math.radians(10), math.radians(10))]
    poses = np.stack([_pose(layout, s, *o) for s in states for o in box])
    want = np.repeat(np.array([table[s] for s in states]), len(box))
    got = np.asarray(jax.jit(jax.vmap(policy))(jnp.asarray(poses)))
    assert got.dtype == np.int32
    np.testing.assert_array_equal(got, want)
    # Yaw wrapped by +-2 pi and negative yaws give the same heading.
    wrapped = poses.copy()
    wrapped[:, 2] -= 2 * math.pi
    np.testing.assert_array_equal(np.asarray(jax.vmap(policy)(jnp.asarray(wrapped))), want)
    # Greedy rollouts with fresh pose noise every step still take exactly cost_to_go steps.
    steps, ctg = _greedy_rollout(layout, policy, states, noise=(0.2, 0.2, math.radians(10)), seed=1)
    assert (steps == np.array([ctg[s] for s in states])).all()


def test_policy_scalar_jit_goal_and_blocked_cells():
    layout = load("map1")
    policy = jax.jit(astar.make_policy(layout))
    gr, gc = layout.goal
    for h in range(4):
        assert int(policy(jnp.asarray(_pose(layout, (gr, gc, h))))) == 0
    # A pose whose cell is a cube's (possible with a small cube and pose noise) gets a way out.
    blocked = astar.bfs_cost_to_go(layout)
    for r, c, _ in layout.objects:
        for h in range(4):
            state, path = (r, c, h), 0
            while layout.blocked[state[0], state[1]]:
                a = int(policy(jnp.asarray(_pose(layout, state))))
                state, _ = astar.transition(layout, state, a)
                path += 1
                assert path <= 4
            assert blocked[state] < astar.UNREACHABLE
    # Poses outside the grid are clipped to it rather than indexing out of bounds.
    assert int(policy(jnp.asarray([-3.0, -3.0, 0.0]))) in astar.ACTIONS


def test_reward_formula():
    assert astar.episode_reward(5.64) == pytest.approx(0.8144)
    assert astar.episode_reward(10.12) == pytest.approx(0.6352)
    assert astar.episode_reward(1) == pytest.approx(1.0)


def test_mean_optimal_steps():
    corridor = parse(SMALL["corridor"])
    # starts (1,1) and (1,2); headings E, N, W, S -> (2,3,4,3) and (1,2,3,2)
    st = astar.mean_optimal_steps(corridor)
    n = np.array([2, 3, 4, 3, 1, 2, 3, 2], float)
    assert st.n_states == 8
    assert st.steps_mean == pytest.approx(n.mean())
    assert st.steps_std == pytest.approx(n.std())
    assert st.reward_mean == pytest.approx(1 - 0.04 * (n.mean() - 1))
    assert st.reward_std == pytest.approx(0.04 * n.std())
    # 'S' cells restrict the starts.
    st = astar.mean_optimal_steps(parse(SMALL["starts"]))
    assert st.n_states == 8
