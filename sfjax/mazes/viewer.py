"""Top-down pictures of layouts, optionally with an A* path; ``OBJECT_COLORS`` for every renderer.

    python -m sfjax.mazes.viewer OUTDIR [--table]          # OUTDIR/<map>.png for every registered map
    python -m sfjax.mazes.viewer OUTDIR map3 my/maze.txt   # those maps only (OUTDIR/map3.png, OUTDIR/maze.png)

The picture is drawn in the world frame of docs/DESIGN.md (x = col + 0.5 at cell centres,
y = H - row - 0.5, north up), so what you see is what the robot's world looks like from above.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Sequence

import numpy as np

from sfjax.mazes import astar
from sfjax.mazes.world import OBJECT_COLORS, WorldConfig
from sfjax.mazes.layout import Layout, LayoutError, load, registered


WALL_COLOR = (0.25, 0.25, 0.27)
FLOOR_COLOR = (0.93, 0.92, 0.88)
GOAL_COLOR = (0.10, 0.85, 0.20)  # as world.WorldConfig.goal_rgba
PATH_COLOR = (0.10, 0.10, 0.10)

# Drawing sizes (metres; a cell is 1 m). The cube edge is the layout's ``object_size`` header if
# set, else world.WorldConfig.object_size; the goal disc is the visual sphere (0.25 m, as in world.py), not
# the env's success radius (the ``goal_radius`` header).
DEFAULT_OBJECT_SIZE = WorldConfig.object_size
GOAL_DRAW_RADIUS = 0.25


def _cell_xy(layout: Layout, r: int, c: int) -> tuple[float, float]:
    return layout.cell_center(r, c)


def top_down(layout: Layout | str, ax=None, path=None, *, title: str | None = None, grid: bool = True):
    """Draw a layout from above on a matplotlib axis (a new figure if ``ax`` is None); returns ax.

    ``path`` draws an A* path: a start state ``(row, col, h)`` (planned with ``astar.plan``) or a
    pair ``(start, actions)``. The start is a black triangle pointing along its heading, each
    forward move an arrow between cell centres, and each turn a small dot-ring at the cell.
    """
    import matplotlib.pyplot as plt
    from matplotlib import patches

    layout = load(layout)
    H, W = layout.shape
    if ax is None:
        _, ax = plt.subplots(figsize=(0.5 * W + 1, 0.5 * H + 1))
    ax.add_patch(patches.Rectangle((0, 0), W, H, facecolor=FLOOR_COLOR, edgecolor="none", zorder=0))
    for r, c in np.argwhere(layout.walls):
        ax.add_patch(
            patches.Rectangle((c, H - r - 1), 1, 1, facecolor=WALL_COLOR, edgecolor=WALL_COLOR, linewidth=0.5, zorder=1)
        )
    if grid:
        for x in range(W + 1):
            ax.plot([x, x], [0, H], color=(0.8, 0.8, 0.78), linewidth=0.4, zorder=0.5)
        for y in range(H + 1):
            ax.plot([0, W], [y, y], color=(0.8, 0.8, 0.78), linewidth=0.4, zorder=0.5)
    s = float(layout.meta.get("object_size", DEFAULT_OBJECT_SIZE))
    for r, c, letter in layout.objects:
        x, y = _cell_xy(layout, r, c)
        ax.add_patch(
            patches.Rectangle(
                (x - s / 2, y - s / 2),
                s,
                s,
                facecolor=OBJECT_COLORS[letter],
                edgecolor="black",
                linewidth=0.8,
                zorder=2,
            )
        )
        lum = float(np.dot(OBJECT_COLORS[letter], (0.299, 0.587, 0.114)))
        ax.text(x, y, letter, ha="center", va="center", fontsize=8, zorder=3, color="black" if lum > 0.5 else "white")
    gr, gc = layout.goal
    gx, gy = _cell_xy(layout, gr, gc)
    ax.add_patch(
        patches.Circle((gx, gy), GOAL_DRAW_RADIUS, facecolor=GOAL_COLOR, edgecolor="black", linewidth=0.8, zorder=2)
    )

    if path is not None:
        _draw_path(layout, ax, path)

    ax.set_xlim(0, W)
    ax.set_ylim(0, H)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if title is None:
        title = layout.name
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def _draw_path(layout: Layout, ax, path) -> None:
    from matplotlib import patches

    if len(path) == 2 and not np.isscalar(path[0]):
        start, actions = path
    else:
        start, actions = path, None
    start = tuple(int(v) for v in start)
    if actions is None:
        actions = astar.plan(layout, start)
    r, c, h = start
    x, y = _cell_xy(layout, r, c)
    yaw = h * np.pi / 2
    tri = np.array([[0.32, 0.0], [-0.2, 0.2], [-0.2, -0.2]])
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    ax.add_patch(patches.Polygon(tri @ rot.T + (x, y), closed=True, facecolor=PATH_COLOR, zorder=4))
    state = start
    for a in actions:
        nxt, collided = astar.transition(layout, state, a)
        if a == astar.FORWARD and not collided:
            x0, y0 = _cell_xy(layout, state[0], state[1])
            x1, y1 = _cell_xy(layout, nxt[0], nxt[1])
            ax.annotate(
                "",
                xy=(x1, y1),
                xytext=(x0, y0),
                zorder=4,
                arrowprops=dict(
                    arrowstyle="-|>", color=PATH_COLOR, linewidth=1.4, shrinkA=2, shrinkB=2, mutation_scale=10
                ),
            )
        elif a in (astar.LEFT, astar.RIGHT):
            x0, y0 = _cell_xy(layout, state[0], state[1])
            ax.plot([x0], [y0], marker="o", markersize=4, markerfacecolor="none", markeredgecolor=PATH_COLOR, zorder=4)
        state = nxt


def example_start(layout: Layout) -> tuple[int, int, int]:
    """A deterministic example start: the start state farthest from the goal (first in row order)."""
    ctg = astar.bfs_cost_to_go(layout).astype(np.int64)
    ctg[~layout.starts] = -1
    r, c, h = np.unravel_index(int(np.argmax(ctg)), ctg.shape)
    return int(r), int(c), int(h)


def _stem(name: str) -> str:
    """The picture's name: a registered map's own, a layout file's without folder and extension."""
    return name.lower() if name.lower() in registered() else os.path.splitext(os.path.basename(name))[0]


def save_all(outdir: str, names: Sequence[str] | None = None, dpi: int = 120) -> list[str]:
    """Write ``outdir/<name>.png`` for every registered map (or each of ``names``: registered
    names or layout files), each with one example A* path. Every layout is read first: a bad one
    raises LayoutError before anything is written."""
    layouts = [(_stem(name), load(name)) for name in names or registered()]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(outdir, exist_ok=True)
    written = []
    for name, layout in layouts:
        start = example_start(layout)
        actions = astar.plan(layout, start)
        st = astar.mean_optimal_steps(layout)
        H, W = layout.shape
        fig, ax = plt.subplots(figsize=(0.42 * W + 0.6, 0.42 * H + 0.9))
        title = (
            f"{layout.name}: {H}x{W}, step limit {layout.meta.get('step_limit', '-')}\n"
            f"A* mean {st.steps_mean:.2f} steps; path shown: {len(actions)} from {start}"
        )
        top_down(layout, ax=ax, path=(start, actions), title=title)
        fig.tight_layout()
        out = os.path.join(outdir, f"{name}.png")
        fig.savefig(out, dpi=dpi)
        plt.close(fig)
        written.append(out)
    return written


# Tab. I of the paper: A* baseline with the true system model (50 random starts), steps and reward.
PAPER_ASTAR = {"map1": (5.640, 1.747, 0.814, 0.070), "map3": (10.120, 3.438, 0.635, 0.138)}


def maps_table(names: Sequence[str] | None = None) -> str:
    """A markdown table of the maps with their exact A* statistics (``astar.mean_optimal_steps``)."""
    head = (
        "| map | size (H x W) | free cells | objects | step limit | obs | A* steps (ours) "
        "| A* reward (ours) | A* steps (paper) | A* reward (paper) |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name in names or registered():
        lay = load(name)
        st = astar.mean_optimal_steps(lay)
        paper = PAPER_ASTAR.get(name)
        ps, pr = (f"{paper[0]:.2f} ± {paper[1]:.2f}", f"{paper[2]:.3f} ± {paper[3]:.3f}") if paper else ("–", "–")
        letters = "".join(sorted(obj for *_, obj in lay.objects))
        lines.append(
            f"| {name} | {lay.shape[0]} x {lay.shape[1]} | {int(lay.free.sum())} | {len(lay.objects)} ({letters}) "
            f"| {lay.meta.get('step_limit', '–')} | {lay.meta.get('obs', 'default')} "
            f"| {st.steps_mean:.2f} ± {st.steps_std:.2f} | {st.reward_mean:.3f} ± {st.reward_std:.3f} | {ps} | {pr} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="python -m sfjax.mazes.viewer",
        description="Top-down pictures of maze layouts, each with an example A* path: OUTDIR/<map>.png.",
    )
    p.add_argument("outdir", help="folder for <map>.png")
    p.add_argument(
        "maps", nargs="*", help="optional: registered map names or layout files (default: every registered map)"
    )
    p.add_argument("--table", action="store_true", help="also print the markdown table of docs/MAPS.md")
    args = p.parse_args(argv)
    try:
        for path in save_all(args.outdir, args.maps or None):
            print(path)
        if args.table:
            print(maps_table(args.maps or None))
    except LayoutError as e:
        print(f"sfjax.mazes.viewer: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
