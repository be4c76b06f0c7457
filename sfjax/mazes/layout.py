"""Maze layouts as plain text: the first box of the data flow (layout -> world -> env).

A layout file is a grid, one character per 1 m x 1 m cell::

    ; Map1: the base maze (comment lines start with ';')
    ;@ step_limit: 200          (optional header: ';@ key: value')
    #######
    #..#.G#
    #.a...#
    #######

``#`` wall, ``.`` free floor, ``G`` the goal cell (exactly one), ``a``-``z`` obstacle objects
(a cube standing in its cell, one colour per letter), ``S`` a free cell that is also a start cell
(if any ``S`` is present episodes start only on ``S`` cells, otherwise on every free cell but the
goal). Out-of-grid space counts as wall: the world builder closes an open border.

Header keys (all optional; see ``HEADER_KEYS``) let a layout carry its own episode limit, wall and
object sizes, and the observation it was designed for. Files without a header stay valid.

Grid (row, col) has row 0 at the top of the file. The world frame puts cell (r, c) at
``x = c + 0.5, y = H - r - 0.5`` so that "up" in the file is +y (north) in the world.
"""

from __future__ import annotations

import collections
import dataclasses
import os
from typing import Any, Mapping

import numpy as np

from sfjax.mazes import checks

WALL, FREE, GOAL, START = "#", ".", "G", "S"
OBJECTS = "abcdefghijklmnopqrstuvwxyz"
VALID = WALL + FREE + GOAL + START + OBJECTS

# Header keys and their types; defaults live with the env config, so a layout only overrides.
# Values must keep the env config's rules (``checks.RULES``): step_limit an integer >= 1, the
# sizes finite numbers > 0 (object_size at most 1), obs one of gray, rgb, depth.
HEADER_KEYS: Mapping[str, type] = {
    "name": str,
    "step_limit": int,
    "wall_height": float,
    "object_size": float,
    "object_height": float,
    "goal_radius": float,
    "obs": str,
    "description": str,
}

MAPS_DIR = os.path.join(os.path.dirname(__file__), "maps")


class LayoutError(ValueError):
    """A malformed layout; the message starts with ``file:line:col:``."""


@dataclasses.dataclass(frozen=True, eq=False)  # identity hash: usable as a static jit argument
class Layout:
    """A parsed maze. Arrays are read-only numpy (static data, baked into jitted code)."""

    name: str
    source: str  # the file it came from, or "<string>"
    rows: tuple[str, ...]
    walls: np.ndarray  # bool [H, W]
    objects: tuple[tuple[int, int, str], ...]  # (row, col, letter)
    goal: tuple[int, int]
    starts: np.ndarray  # bool [H, W]: cells an episode may start in
    meta: Mapping[str, Any]

    @property
    def shape(self) -> tuple[int, int]:
        return self.walls.shape

    @property
    def blocked(self) -> np.ndarray:
        """bool [H, W]: walls and object cells (not traversable)."""
        b = self.walls.copy()
        for r, c, _ in self.objects:
            b[r, c] = True
        return b

    @property
    def free(self) -> np.ndarray:
        """bool [H, W]: traversable cells, the goal included."""
        return ~self.blocked

    def cell_center(self, row, col):
        """World (x, y) of a cell centre; works on numpy or jax arrays."""
        return col + 0.5, self.shape[0] - row - 0.5

    def world_to_cell(self, x, y):
        """(row, col) of the cell containing world point (x, y) (floats; floor them)."""
        return self.shape[0] - y, x

    def __str__(self) -> str:
        return "\n".join(self.rows)


def _err(source: str, line: int, col: int, msg: str) -> LayoutError:
    return LayoutError(f"{source}:{line}:{col}: {msg}")


def header_value(key: str, text: str, source: str = "<string>", lineno: int = 1):
    """The value of header line ``;@ key: text``, checked by ``checks.RULES`` (the env config's
    rules); LayoutError ``file:line:col: key: problem (valid: ...)``."""
    try:
        value = HEADER_KEYS[key](text)
    except ValueError:
        value = text  # not a number: the rule names the problem
    bad = checks.problem(key, value)
    if bad:
        raise _err(source, lineno, 3, bad)
    return value


def parse(text: str, source: str = "<string>", name: str | None = None) -> Layout:
    """Parse layout text; raises LayoutError naming file, line and column of the first problem.
    A leading UTF-8 byte-order mark is dropped."""
    text = text.removeprefix("\ufeff")
    meta: dict[str, Any] = {}
    grid: list[tuple[int, str]] = []  # (1-based file line, row text)
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.rstrip("\r\n").rstrip()
        if line.startswith(";@"):
            if grid:
                raise _err(source, lineno, 1, "header lines (';@ key: value') must come before the grid")
            body = line[2:].strip()
            if ":" not in body:
                raise _err(source, lineno, 3, f"expected ';@ key: value', got {body!r}")
            key, value = (s.strip() for s in body.split(":", 1))
            if key not in HEADER_KEYS:
                raise _err(source, lineno, 3, f"unknown header key {key!r}; valid keys: {', '.join(HEADER_KEYS)}")
            meta[key] = header_value(key, value, source, lineno)
            continue
        if line.startswith(";"):
            continue
        if not line:
            if grid:  # a blank line ends nothing, but inside the grid it is a ragged (empty) row
                grid.append((lineno, line))
            continue
        grid.append((lineno, line))
    while grid and not grid[-1][1]:
        grid.pop()
    if not grid:
        raise _err(source, 1, 1, "expected a grid of '#', '.', 'G', 'S' and 'a'-'z' rows, found none")

    width = len(grid[0][1])
    goals, objects = [], []
    for lineno, row in grid:
        if len(row) != width:
            raise _err(
                source,
                lineno,
                min(len(row), width) + 1,
                f"ragged row: expected {width} characters like the first grid row, got {len(row)}",
            )
        for c, ch in enumerate(row):
            if ch not in VALID:
                raise _err(
                    source,
                    lineno,
                    c + 1,
                    f"unknown character {ch!r}; expected '#' wall, '.' free, 'G' goal, 'S' start or 'a'-'z' object",
                )
    rows = tuple(r for _, r in grid)
    h = len(rows)
    walls = np.zeros((h, width), bool)
    start_marks = np.zeros((h, width), bool)
    for r, (lineno, row) in enumerate(grid):
        for c, ch in enumerate(row):
            if ch == WALL:
                walls[r, c] = True
            elif ch == GOAL:
                goals.append((r, c, lineno))
            elif ch == START:
                start_marks[r, c] = True
            elif ch in OBJECTS:
                objects.append((r, c, ch))
    if not goals:
        raise _err(source, grid[0][0], 1, "no goal: expected exactly one 'G' cell")
    if len(goals) > 1:
        (r1, c1, l1), (r2, c2, l2) = goals[:2]
        raise _err(
            source, l2, c2 + 1, f"second goal: expected exactly one 'G', another is at line {l1}, column {c1 + 1}"
        )
    gr, gc, _ = goals[0]

    blocked = walls.copy()
    for r, c, _ in objects:
        blocked[r, c] = True
    free = ~blocked
    starts = start_marks if start_marks.any() else free.copy()
    starts[gr, gc] = False
    if not starts.any():
        raise _err(source, grid[0][0], 1, "no free cell to start from: the goal is the only free cell")

    # Every free cell must reach the goal (4-connected), else random starts could be unsolvable.
    seen = np.zeros_like(free)
    seen[gr, gc] = True
    queue = collections.deque([(gr, gc)])
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < width and free[rr, cc] and not seen[rr, cc]:
                seen[rr, cc] = True
                queue.append((rr, cc))
    unreachable = np.argwhere(free & ~seen)
    if len(unreachable):
        r, c = unreachable[0]
        raise _err(
            source,
            grid[r][0],
            int(c) + 1,
            f"free cell (row {r}, col {c}) cannot reach the goal; {len(unreachable)} such cell(s): "
            "wall them off or open a path",
        )

    for a in (walls, starts):
        a.setflags(write=False)
    return Layout(
        name=meta.get("name") or name or os.path.splitext(os.path.basename(source))[0],
        source=source,
        rows=rows,
        walls=walls,
        objects=tuple(objects),
        goal=(gr, gc),
        starts=starts,
        meta=dict(meta),
    )


def registered() -> list[str]:
    """Names of the layouts shipped with sfjax (``sfjax/mazes/maps/*.txt``)."""
    return sorted(f[:-4] for f in os.listdir(MAPS_DIR) if f.endswith(".txt"))


def load(name_or_path: str | os.PathLike | Layout) -> Layout:
    """A registered layout by name (``"map3"``, case-insensitive) or a layout file by path."""
    if isinstance(name_or_path, Layout):
        return name_or_path
    s = os.fspath(name_or_path)
    key = s.lower()
    if key in registered():
        path = os.path.join(MAPS_DIR, key + ".txt")
    elif os.path.isfile(s):
        path = s
    else:
        raise LayoutError(
            f"unknown layout {s!r}: not a registered name ({', '.join(registered())}) nor an existing file"
        )
    with open(path, "rb") as f:
        raw = f.read()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise LayoutError(f"{path}: not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start})") from None
    return parse(text, source=path)
