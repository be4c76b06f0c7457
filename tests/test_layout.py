"""Layout parsing: the format, the registry, and errors that name file, line and column."""

import pytest

from sfjax.mazes import layout

GOOD = """; a comment
;@ step_limit: 99
#####
#S.G#
#a..#
#####
"""


def test_parse_good():
    lay = layout.parse(GOOD, source="good.txt")
    assert lay.shape == (4, 5)
    assert lay.goal == (1, 3)
    assert lay.objects == ((2, 1, "a"),)
    assert lay.meta["step_limit"] == 99
    assert lay.starts.sum() == 1 and lay.starts[1, 1]  # 'S' restricts starts
    assert not lay.free[2, 1] and lay.free[1, 3]
    assert lay.cell_center(1, 3) == (3.5, 2.5)


def test_starts_default_to_free_cells_but_goal():
    lay = layout.parse("####\n#.G#\n#..#\n####")
    assert lay.starts.sum() == 3 and not lay.starts[lay.goal]


@pytest.mark.parametrize(
    "text, where, what",
    [
        ("####\n#.G#\n#..\n####", "t.txt:3:4", "ragged row"),
        ("####\n#.G#\n#.x#\n####", None, None),  # 'x' is an object letter: valid
        ("####\n#.G#\n#.*#\n####", "t.txt:3:3", "unknown character '*'"),
        ("####\n#..#\n####", "t.txt:1:1", "no goal"),
        ("#####\n#G.G#\n#####", "t.txt:2:4", "second goal"),
        ("######\n#.G#.#\n######", "t.txt:2:5", "cannot reach the goal"),
        ("###\n#G#\n###", "t.txt:1:1", "no free cell to start from"),
        (";@ colour: red\n###\n#G.\n###", "t.txt:1:3", "unknown header key 'colour'"),
        (";@ step_limit: many\n####\n#G.#\n####", "t.txt:1:3", "step_limit: 'many' is not an integer (valid: an"),
        ("", "t.txt:1:1", "found none"),
    ],
)
def test_errors_name_file_line_column(text, where, what):
    if where is None:
        layout.parse(text, source="t.txt")
        return
    with pytest.raises(layout.LayoutError) as e:
        layout.parse(text, source="t.txt")
    assert str(e.value).startswith(where + ":"), str(e.value)
    assert what in str(e.value)


def test_unreachable_names_a_cell():
    with pytest.raises(layout.LayoutError, match=r"free cell \(row 1, col 4\)"):
        layout.parse("######\n#.G#.#\n######", source="t.txt")


def test_registry_and_paths(tmp_path):
    names = layout.registered()
    assert {f"map{i}" for i in range(1, 8)} <= set(names)
    assert layout.load("Map1").name == "map1"
    p = tmp_path / "mine.txt"
    p.write_text(GOOD)
    assert layout.load(str(p)).name == "mine"
    with pytest.raises(layout.LayoutError, match="map1"):  # lists the valid names
        layout.load("no_such_maze")


HEADED = "####\n#G.#\n####"


@pytest.mark.parametrize(
    "header, says",
    [
        ("obs: nope", "obs: 'nope' is not a valid choice (valid: gray, rgb, depth)"),
        ("wall_height: -3", "wall_height: -3.0 is out of range (valid: a finite number > 0)"),
        ("wall_height: nan", "wall_height: nan is not finite (valid: a finite number > 0)"),
        ("object_height: inf", "object_height: inf is not finite (valid: a finite number > 0)"),
        ("object_size: 1.2", "object_size: 1.2 is out of range (valid: a finite number in (0, 1])"),
        ("step_limit: -5", "step_limit: -5 is out of range (valid: an integer >= 1)"),
        ("step_limit: 0", "step_limit: 0 is out of range (valid: an integer >= 1)"),
        ("step_limit: 2.5", "step_limit: '2.5' is not an integer (valid: an integer >= 1)"),
        ("goal_radius: 0", "goal_radius: 0.0 is out of range (valid: a finite number > 0)"),
        ("goal_radius: -0.5", "goal_radius: -0.5 is out of range (valid: a finite number > 0)"),
        ("goal_radius: wide", "goal_radius: 'wide' is not a number (valid: a finite number > 0)"),
    ],
)
def test_bad_header_values_name_file_line_key_and_range(header, says):
    text = f"; a comment\n;@ name: h\n;@ {header}\n{HEADED}"
    with pytest.raises(layout.LayoutError) as e:
        layout.parse(text, source="h.txt")
    assert str(e.value) == f"h.txt:3:3: {says}"


def test_good_header_values_are_kept():
    lay = layout.parse(f";@ obs: depth\n;@ wall_height: 2\n;@ goal_radius: 0.25\n{HEADED}")
    assert lay.meta == {"obs": "depth", "wall_height": 2.0, "goal_radius": 0.25}


def test_utf8_bom_is_dropped_and_other_bytes_are_refused(tmp_path):
    p = tmp_path / "bom.txt"
    p.write_bytes(b"\xef\xbb\xbf;@ step_limit: 9\n" + HEADED.encode())
    lay = layout.load(str(p))
    assert lay.meta["step_limit"] == 9 and lay.shape == (3, 4)
    assert layout.parse("\ufeff" + HEADED).shape == (3, 4)
    p.write_bytes(b"####\n#G\xff#\n####")  # a Latin-1 byte at offset 5 + 2
    with pytest.raises(layout.LayoutError) as e:
        layout.load(str(p))
    assert str(e.value) == f"{p}: not UTF-8 text (byte 0xff at offset 7)"
