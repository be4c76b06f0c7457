"""The shipped maps: they parse, carry the paper's step limits, and relate to each other as the
paper says (Map2 = Map1 + walls; Map4 = Map3's walls, objects and goal moved; Map6/7 = Map5 with
objects and target moved). Also the calibration against the paper's A* rows (Tab. I)."""

import itertools
import os

import numpy as np
import pytest

from sfjax.mazes import astar
from sfjax.mazes.layout import MAPS_DIR, load, parse, registered

MAPS = [f"map{i}" for i in range(1, 8)]
STEP_LIMIT = {"map1": 200, "map2": 200, "map3": 500, "map4": 500, "map5": 500, "map6": 500, "map7": 500}


def _grid(layout):
    return np.array([list(r) for r in layout.rows])


def _ring(a):
    return np.concatenate([a[0], a[-1], a[1:-1, 0], a[1:-1, -1]])


def test_all_maps_registered():
    assert set(MAPS) <= set(registered())


@pytest.mark.parametrize("name", MAPS)
def test_map_parses_with_header_and_comments(name):
    path = os.path.join(MAPS_DIR, name + ".txt")
    with open(path, encoding="utf-8") as f:
        text = f.read()
    first = text.splitlines()[0]
    assert first.startswith(";") and not first.startswith(";@"), "a map starts with its description"
    layout = parse(text, source=path)
    assert layout.name == name
    assert layout.meta["step_limit"] == STEP_LIMIT[name]
    assert layout.meta.get("description")
    assert layout.meta.get("obs") == ("depth" if name in ("map5", "map6", "map7") else None)
    # Closed by walls, objects are several distinct letters, and no object seals a cell off
    # (parse checks that every free cell reaches the goal).
    assert _ring(layout.walls).all()
    letters = [l for _, _, l in layout.objects]
    assert len(letters) == len(set(letters)) >= 3


def test_map_sizes():
    assert all(6 <= s <= 8 for s in load("map1").shape)
    assert all(10 <= s <= 12 for s in load("map3").shape)


def test_map1_goal2_is_map1_with_the_goal_moved():
    m1, g2 = load("map1"), load("map1_goal2")
    assert m1.shape == g2.shape and np.array_equal(m1.free, g2.free)  # same walls
    assert sorted(m1.objects) == sorted(g2.objects)  # same cubes
    assert g2.goal != m1.goal and g2.goal == (1, 6)


def test_map2_is_map1_plus_walls():
    m1, m2 = load("map1"), load("map2")
    g1, g2 = _grid(m1), _grid(m2)
    assert g1.shape == g2.shape and m1.goal == m2.goal
    diff = g1 != g2
    assert diff.any()
    assert (g1[diff] == ".").all() and (g2[diff] == "#").all()
    assert m1.objects == m2.objects
    # More walls make it harder: A* episodes get longer on average.
    assert astar.mean_optimal_steps(m2).steps_mean > astar.mean_optimal_steps(m1).steps_mean


def test_map4_keeps_map3_walls_moves_goal_and_objects():
    m3, m4 = load("map3"), load("map4")
    assert m3.shape == m4.shape
    assert (_ring(m3.walls) == _ring(m4.walls)).all()
    assert (m3.walls == m4.walls).all()  # the room walls and doors are kept too
    assert m3.goal != m4.goal
    cells3 = {(r, c) for r, c, _ in m3.objects}
    cells4 = {(r, c) for r, c, _ in m4.objects}
    assert not cells3 & cells4, "every object is moved"
    # Map3: goal in the centre of an open area (no wall within one cell);
    # Map4: goal in a corner (walls on two perpendicular sides).
    gr, gc = m3.goal
    assert not m3.walls[gr - 1 : gr + 2, gc - 1 : gc + 2].any()
    gr, gc = m4.goal
    vertical = m4.walls[gr - 1, gc] or m4.walls[gr + 1, gc]
    horizontal = m4.walls[gr, gc - 1] or m4.walls[gr, gc + 1]
    assert vertical and horizontal


@pytest.mark.parametrize("name", ["map6", "map7"])
def test_map6_map7_move_map5_objects_and_target(name):
    m5, m = load("map5"), load(name)
    assert m5.shape == m.shape and (m5.walls == m.walls).all()
    assert m.goal != m5.goal
    cells5 = {(r, c) for r, c, _ in m5.objects}
    cells = {(r, c) for r, c, _ in m.objects}
    assert not cells5 & cells
    assert sorted(l for *_, l in m.objects) == sorted(l for *_, l in m5.objects)


def test_map5_target_in_centre_map6_map7_differ():
    m5 = load("map5")
    H, W = m5.shape
    assert m5.goal == (H // 2, W // 2)
    m6, m7 = load("map6"), load("map7")
    assert m6.goal != m7.goal and set(m6.objects) != set(m7.objects)


def test_calibration_against_paper_astar_rows():
    # Tab. I: A* baseline 5.640 steps / 0.814 reward on Map1, 10.120 / 0.635 on Map3.
    s1 = astar.mean_optimal_steps(load("map1"))
    s3 = astar.mean_optimal_steps(load("map3"))
    assert s1.steps_mean == pytest.approx(5.64, abs=0.15)
    assert s1.reward_mean == pytest.approx(0.814, abs=0.01)
    assert s3.steps_mean == pytest.approx(10.12, abs=0.15)
    assert s3.reward_mean == pytest.approx(0.635, abs=0.01)


def test_object_colors_palette():
    from sfjax.mazes.viewer import GOAL_COLOR, OBJECT_COLORS

    assert sorted(OBJECT_COLORS) == list("abcdefghijklmnopqrstuvwxyz")
    cols = np.array(list(OBJECT_COLORS.values()), float)
    assert cols.shape == (26, 3) and (cols >= 0).all() and (cols <= 1).all()
    dmin = min(np.linalg.norm(a - b) for a, b in itertools.combinations(cols, 2))
    assert dmin > 0.15
    assert np.linalg.norm(cols - np.array(GOAL_COLOR), axis=1).min() > 0.3  # no cube looks like the goal


def test_viewer_writes_png(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from sfjax.mazes import viewer

    (out,) = viewer.save_all(str(tmp_path), ["map1"], dpi=40)
    with open(out, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
