"""The A* baseline "with the true system model" (paper Sec. V, Tab. I: the ``A* baseline`` rows).

The planner works on the discrete lattice of docs/DESIGN.md: a state is ``(row, col, h)`` with
``h`` in {0: east, 1: north, 2: west, 3: south}; the four actions are 0 stand still, 1 turn left
(h+1 mod 4), 2 turn right (h-1 mod 4), 3 go straight one cell along the heading. Every action
costs 1. Going straight into a blocked (wall or object) or out-of-grid cell leaves the state
unchanged (a collision, never optimal). The goal is reached in the goal cell with any heading.

Public API
----------
``transition(layout, state, action) -> (state, collided)``   the true grid model.
``plan(layout, start) -> list[int]``                         A* (heap, admissible heuristic).
``bfs_cost_to_go(layout) -> int32 [H, W, 4]``                exact optimal action counts.
``action_table(layout) -> int32 [H, W, 4]``                  the greedy optimal action per state.
``make_policy(layout) -> policy(pose) -> int32 action``      jit/vmap-able, replans from the true pose.
``mean_optimal_steps(layout) -> OptimalStats``               calibration numbers (Tab. I A* rows).

Episode reward of an optimal episode of ``n`` actions (the last one enters the goal and earns +1
instead of -0.04): ``1 - 0.04 (n - 1)``; e.g. the paper's Map1 A* row, 5.64 steps -> 0.8144.
"""

from __future__ import annotations

import collections
import heapq
import math
from typing import Callable, NamedTuple, Sequence

import numpy as np

from sfjax.mazes.layout import Layout

# Heading h -> (d_row, d_col): east, north, west, south.
DROW = (0, -1, 0, 1)
DCOL = (1, 0, -1, 0)
STAND, LEFT, RIGHT, FORWARD = 0, 1, 2, 3
ACTIONS = (STAND, LEFT, RIGHT, FORWARD)
# Fixed tie-break among equally good actions: the first in this order wins.
TIE_BREAK = (FORWARD, LEFT, RIGHT, STAND)

#: Cost-to-go of blocked cells and of states that cannot reach the goal. Large, but small enough
#: that ``1 + UNREACHABLE`` (and sums of a few) stay far from int32 overflow.
UNREACHABLE = 1_000_000

STEP_REWARD, GOAL_REWARD = -0.04, 1.0


def episode_reward(n_steps):
    """Return of an episode that reaches the goal on its ``n_steps``-th action without collisions."""
    return GOAL_REWARD + STEP_REWARD * (np.asarray(n_steps, dtype=np.float64) - 1.0)


# ----------------------------------------------------------------------------------- grid model
def transition(layout: Layout, state: Sequence[int], action: int) -> tuple[tuple[int, int, int], bool]:
    """The true model: next ``(row, col, h)`` and whether the action collided."""
    return _step(layout.blocked, tuple(int(s) for s in state), int(action))


def _step(blocked: np.ndarray, state: tuple[int, int, int], action: int):
    r, c, h = state
    if action == STAND:
        return (r, c, h), False
    if action == LEFT:
        return (r, c, (h + 1) % 4), False
    if action == RIGHT:
        return (r, c, (h - 1) % 4), False
    if action == FORWARD:
        rr, cc = r + DROW[h], c + DCOL[h]
        hh, ww = blocked.shape
        if 0 <= rr < hh and 0 <= cc < ww and not blocked[rr, cc]:
            return (rr, cc, h), False
        return (r, c, h), True
    raise ValueError(f"unknown action {action!r}; expected 0 stand, 1 left, 2 right, 3 forward")


# -------------------------------------------------------------------------------------- A* search
def _turns_lower_bound(h: int, drow: int, dcol: int) -> int:
    """Fewest 90-degree turns before the robot has faced every direction it must still move in.

    The goal lies ``drow`` rows and ``dcol`` columns away; each nonzero component needs at least
    one forward step in its direction, which needs the robot to face that direction once.
    """
    need = set()
    if dcol > 0:
        need.add(0)
    if dcol < 0:
        need.add(2)
    if drow < 0:
        need.add(1)
    if drow > 0:
        need.add(3)
    if not need:
        return 0
    if len(need) == 1:
        (d,) = need
        return min((d - h) % 4, (h - d) % 4)  # 0 same, 1 perpendicular, 2 opposite
    # Two perpendicular directions: one turn if already facing one of them, otherwise two.
    return 1 if h in need else 2


def heuristic(layout: Layout, state: Sequence[int]) -> int:
    """Admissible (and consistent) A* heuristic: Manhattan distance + a lower bound on the turns."""
    r, c, h = state
    gr, gc = layout.goal
    return abs(gr - r) + abs(gc - c) + _turns_lower_bound(h, gr - r, gc - c)


def plan(layout: Layout, start: Sequence[int]) -> list[int]:
    """An optimal action sequence from ``start = (row, col, h)`` to the goal cell (A* search).

    Returns ``[]`` if the start is already in the goal cell. Raises ``ValueError`` if the start is
    blocked or out of the grid, or the goal is unreachable (cannot happen for a parsed layout).
    Among optimal plans, ties are broken by the A* queue (f, then g, then insertion order), so
    the plan may differ from the policy's choice but always has the same length.
    """
    blocked = layout.blocked
    H, W = blocked.shape
    r0, c0, h0 = (int(s) for s in start)
    if not (0 <= r0 < H and 0 <= c0 < W) or blocked[r0, c0] or not 0 <= h0 < 4:
        raise ValueError(f"start {tuple(start)} is not a free (row, col, h) state of layout {layout.name!r}")
    gr, gc = layout.goal
    s0 = (r0, c0, h0)
    g = {s0: 0}
    parent: dict[tuple[int, int, int], tuple[tuple[int, int, int], int]] = {}
    counter = 0
    heap = [(heuristic(layout, s0), 0, counter, s0)]
    while heap:
        f, gs, _, s = heapq.heappop(heap)
        if gs > g[s]:
            continue  # stale entry
        if (s[0], s[1]) == (gr, gc):
            actions = []
            while s != s0:
                s, a = parent[s]
                actions.append(a)
            return actions[::-1]
        for a in TIE_BREAK:
            nxt, collided = _step(blocked, s, a)
            if collided or nxt == s:
                continue  # self-loops (stand still, collisions) never help
            ng = gs + 1
            if ng < g.get(nxt, math.inf):
                g[nxt] = ng
                parent[nxt] = (s, a)
                counter += 1
                heapq.heappush(heap, (ng + heuristic(layout, nxt), ng, counter, nxt))
    raise ValueError(f"goal {layout.goal} unreachable from {tuple(start)} in layout {layout.name!r}")


# --------------------------------------------------------------------------- exact cost-to-go
def _reverse_bfs(blocked: np.ndarray, goal: tuple[int, int], exits: bool) -> np.ndarray:
    """Reverse BFS from the goal-cell states over the unit-cost lattice.

    With ``exits`` blocked cells are allowed as *sources* of a forward move into a free cell
    (you cannot enter them, but a noisy pose may discretise into one); their values then tell
    the policy how to get out. Without it, blocked cells stay UNREACHABLE.
    """
    H, W = blocked.shape
    dist = np.full((H, W, 4), UNREACHABLE, dtype=np.int64)
    gr, gc = goal
    queue = collections.deque()
    for h in range(4):
        dist[gr, gc, h] = 0
        queue.append((gr, gc, h))
    while queue:
        r, c, h = queue.popleft()
        d = dist[r, c, h] + 1
        # Predecessors: a turn into heading h (from h-1 by a left turn, from h+1 by a right turn) ...
        preds = [(r, c, (h - 1) % 4), (r, c, (h + 1) % 4)]
        # ... and a forward move along h from the cell behind (only if (r, c) is enterable).
        if not blocked[r, c]:
            pr, pc = r - DROW[h], c - DCOL[h]
            if 0 <= pr < H and 0 <= pc < W and (exits or not blocked[pr, pc]):
                preds.append((pr, pc, h))
        for p in preds:
            if blocked[p[0], p[1]] and not exits:
                continue
            if dist[p] > d:
                dist[p] = d
                queue.append(p)
    return dist


def bfs_cost_to_go(layout: Layout) -> np.ndarray:
    """int32 [H, W, 4]: optimal number of actions to reach the goal cell from every state.

    0 in the goal cell (every heading). Blocked cells (walls, objects) and states that cannot
    reach the goal hold the sentinel ``UNREACHABLE`` (= 1_000_000).
    """
    dist = _reverse_bfs(layout.blocked, layout.goal, exits=False)
    return dist.astype(np.int32)


def _best_actions(blocked: np.ndarray, goal: tuple[int, int], dist: np.ndarray) -> np.ndarray:
    H, W = blocked.shape
    table = np.zeros((H, W, 4), dtype=np.int32)
    for r in range(H):
        for c in range(W):
            if (r, c) == tuple(goal):
                continue  # stand still at the goal
            for h in range(4):
                best_a, best_v = STAND, math.inf
                for a in TIE_BREAK:
                    nxt, _ = _step(blocked, (r, c, h), a)
                    v = 1 + dist[nxt]
                    if v < best_v:
                        best_a, best_v = a, v
                table[r, c, h] = best_a
    return table


def action_table(layout: Layout) -> np.ndarray:
    """int32 [H, W, 4]: the action minimising ``1 + cost_to_go(next state)`` in every state.

    Ties go to the first action of ``TIE_BREAK`` (forward, left, right, stand). The goal cell
    holds 0 (stand still). A blocked cell (a noisy pose may discretise into an object's cell)
    holds the best way out of it: it may be left by a forward move into a free cell. Wall cells
    enclosed by other walls hold 0.
    """
    blocked = layout.blocked
    dist = _reverse_bfs(blocked, layout.goal, exits=True)
    return _best_actions(blocked, layout.goal, dist)


# ------------------------------------------------------------------------------- jax policy
def pose_to_state(layout: Layout, pose):
    """jax: world pose (x, y, yaw) -> lattice (row, col, h) int32, clipped to the grid.

    ``col = floor(x)``, ``row = floor(H - y)``, ``h = round(yaw / (pi/2)) mod 4``.
    """
    import jax.numpy as jnp

    H, W = layout.shape
    pose = jnp.asarray(pose)
    x, y, yaw = pose[..., 0], pose[..., 1], pose[..., 2]
    col = jnp.clip(jnp.floor(x), 0, W - 1).astype(jnp.int32)
    row = jnp.clip(jnp.floor(H - y), 0, H - 1).astype(jnp.int32)
    h = jnp.mod(jnp.round(yaw / (jnp.pi / 2)), 4).astype(jnp.int32)
    return row, col, h


def make_policy(layout: Layout) -> Callable:
    """A pure jax function ``policy(pose) -> int32 action`` replanning from the true pose.

    ``pose = (x, y, yaw)`` in the world frame (float array of shape [3]; extra leading axes also
    work, or use ``jax.vmap``). The pose is discretised with :func:`pose_to_state` and the action
    is looked up in :func:`action_table` (baked into the function as a constant), i.e. the action
    minimising ``1 + cost_to_go(next)`` with the fixed tie-break. Returns 0 in the goal cell.
    """
    import jax.numpy as jnp

    table = np.asarray(action_table(layout))

    def policy(pose):
        row, col, h = pose_to_state(layout, pose)
        return jnp.asarray(table)[row, col, h]

    return policy


# ------------------------------------------------------------------------------- calibration
class OptimalStats(NamedTuple):
    steps_mean: float
    steps_std: float
    reward_mean: float
    reward_std: float
    n_states: int  # start cells x 4 headings

    def __str__(self) -> str:
        return (
            f"{self.steps_mean:.2f} +- {self.steps_std:.2f} steps, reward {self.reward_mean:.3f} "
            f"+- {self.reward_std:.3f} over {self.n_states} start states"
        )


def mean_optimal_steps(layout: Layout) -> OptimalStats:
    """Exact expectation over a uniformly random start cell (``layout.starts``) and heading.

    Steps are the optimal action counts (``bfs_cost_to_go``); the reward of an episode of ``n``
    steps is ``1 - 0.04 (n - 1)``. Standard deviations are population (ddof=0) over start states,
    comparable to the paper's "± one standard deviation" over 50 random episodes.
    """
    ctg = bfs_cost_to_go(layout)
    n = ctg[layout.starts].reshape(-1).astype(np.float64)  # [n_cells * 4]
    if (n >= UNREACHABLE).any():
        raise ValueError(f"layout {layout.name!r} has start states that cannot reach the goal")
    rew = episode_reward(n)
    return OptimalStats(float(n.mean()), float(n.std()), float(rew.mean()), float(rew.std()), int(n.size))
