"""Layout -> MJCF world: walls, objects, goal, floor and the Pioneer-like robot with its camera.

Walls are merged into as few axis-aligned boxes as the grid allows (row runs, then stacked runs),
because every wall geom costs both the contact search of each physics substep and a slab test of
every camera ray. All static geoms are world-fixed and unrotated, which the fused caster relies on.

The robot is a planar body (slide x, slide y, hinge yaw) driven by velocity actuators; the
differential-drive constraint (no sideways wheel motion) is imposed by the controller in
`robot.py`, which only ever commands velocity along the heading. Its collider is one sphere whose
radius is the distance from the Pioneer 3-DX's centre to its bumper (0.455 m x 0.381 m base): a
sphere is rotation-invariant, cheap in MJX, and touches walls where the real base would.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sfjax.mazes.layout import OBJECTS, Layout

ROBOT_BODY = "robot"
CAMERA = "egocentric"
GOAL_GEOM = "goal"
FLOOR_GEOM = "floor"
ROBOT_GROUP = 3  # geom group of the robot's own geoms: never seen by its camera


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """Geometry and physics constants. Sizes in metres, speeds in m/s and rad/s."""

    wall_height: float = 1.5  # taller than the camera's view at 1 m, so corridors read as corridors
    object_size: float = 0.8  # cube edge: a bumped robot stays out of the cube's cell; 0.36 m clearance beside it
    object_height: float = 0.8  # cubes, as the paper says; taller than the camera, so they occlude
    goal_radius_visual: float = 0.25  # the green sphere the camera sees
    robot_radius: float = 0.24  # Pioneer 3-DX: 0.455 m x 0.381 m base
    robot_mass: float = 9.0  # Pioneer 3-DX: 9 kg
    camera_height: float = 0.30  # lens height above the floor
    camera_forward: float = 0.0  # lens above the base centre: the view from a cell centre shows
    # the floor and the neighbouring cells even when the robot faces a wall 0.5 m away
    camera_fovy: float = 75.0  # degrees, vertical (square images: also horizontal)
    timestep: float = 0.1  # physics step (s); substeps per action come from robot config
    contact_condim: int = 3  # 3: frictional contacts; 1: frictionless (cheaper solve)
    contact_margin: float = 0.2  # m: contacts are listed this early (no force before touching)
    # MJX solves every candidate contact (robot x every box) every substep, most of them far away;
    # keep only the max_contacts nearest by distance (MJX's max_contact_points; 0 = all). A
    # sphere of 0.24 m with a 0.2 m margin touches at most 3 boxes at once (a corner).
    max_contacts: int = 4
    actuator_kv: float = 400.0  # velocity servo gain; stable with implicitfast at this timestep
    wall_rgba: tuple = (0.62, 0.62, 0.66, 1.0)
    floor_rgba: tuple = (0.82, 0.78, 0.70, 1.0)
    goal_rgba: tuple = (0.10, 0.85, 0.20, 1.0)


# One fixed, distinct colour per object letter (RGB in [0, 1]), shared with the 3D renderer.
# No bright green: that is the goal's colour.
OBJECT_COLORS: dict[str, tuple[float, float, float]] = {
    "a": (0.90, 0.10, 0.10),  # red
    "b": (0.10, 0.35, 0.90),  # blue
    "c": (0.95, 0.85, 0.10),  # yellow
    "d": (0.85, 0.20, 0.80),  # magenta
    "e": (1.00, 0.55, 0.00),  # orange
    "f": (0.10, 0.80, 0.90),  # cyan
    "g": (0.45, 0.15, 0.65),  # purple
    "h": (0.55, 0.35, 0.15),  # brown
    "i": (1.00, 0.65, 0.80),  # pink
    "j": (0.05, 0.10, 0.40),  # navy
    "k": (0.97, 0.97, 0.97),  # white
    "l": (0.08, 0.08, 0.08),  # black
    "m": (0.55, 0.55, 0.10),  # olive
    "n": (0.00, 0.50, 0.50),  # teal
    "o": (0.50, 0.00, 0.15),  # maroon
    "p": (0.70, 0.60, 1.00),  # lavender
    "q": (1.00, 0.45, 0.40),  # salmon
    "r": (0.75, 0.70, 0.45),  # khaki
    "s": (0.45, 0.78, 1.00),  # sky blue
    "t": (0.70, 0.30, 0.50),  # plum
    "u": (1.00, 0.87, 0.62),  # peach
    "v": (0.30, 0.30, 0.65),  # slate blue
    "w": (0.60, 0.60, 0.60),  # grey
    "x": (0.75, 0.40, 0.05),  # ochre
    "y": (0.15, 0.55, 0.75),  # steel blue
    "z": (0.35, 0.18, 0.05),  # dark brown
}
assert set(OBJECT_COLORS) == set(OBJECTS)


def merge_walls(walls: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover wall cells with disjoint rectangles (r0, c0, r1, c1), inclusive; few, not optimal."""
    runs: list[list[int]] = []  # open rectangles [r0, c0, r1, c1]
    out = []
    for r in range(walls.shape[0]):
        row_runs, c = [], 0
        while c < walls.shape[1]:
            if walls[r, c]:
                c0 = c
                while c < walls.shape[1] and walls[r, c]:
                    c += 1
                row_runs.append((c0, c - 1))
            else:
                c += 1
        still = []
        for rect in runs:
            if (rect[1], rect[3]) in row_runs:
                row_runs.remove((rect[1], rect[3]))
                rect[2] = r
                still.append(rect)
            else:
                out.append(tuple(rect))
        runs = still + [[r, c0, r, c1] for c0, c1 in row_runs]
    out.extend(tuple(rect) for rect in runs)
    return sorted(out)


def _f(*xs) -> str:
    return " ".join(f"{x:.6g}" for x in xs)


def build_mjcf(layout: Layout, cfg: WorldConfig = WorldConfig()) -> str:
    """The MJCF text of a layout's world. Geom names: floor, wall_<i>, obj_<letter>_<i>, goal, robot."""
    h, w = layout.shape
    walls = layout.walls
    # Close an open border so the robot can never leave the grid.
    border = np.zeros((h + 2, w + 2), bool)
    border[0, :] = border[-1, :] = border[:, 0] = border[:, -1] = True
    padded = np.zeros((h + 2, w + 2), bool)
    padded[1:-1, 1:-1] = walls
    if (border & ~padded).any():
        walls_plus = padded | border
        off = -1
    else:
        walls_plus, off = walls, 0
    geoms = []
    for i, (r0, c0, r1, c1) in enumerate(merge_walls(walls_plus)):
        # cell (r, c) spans x in [c, c+1], y in [h-r-1, h-r]; offset for the padded border.
        x0, x1 = c0 + off, c1 + off + 1
        y0, y1 = h - (r1 + off) - 1, h - (r0 + off)
        geoms.append(
            f'<geom name="wall_{i}" type="box" pos="{_f((x0 + x1) / 2, (y0 + y1) / 2, cfg.wall_height / 2)}" '
            f'size="{_f((x1 - x0) / 2, (y1 - y0) / 2, cfg.wall_height / 2)}" rgba="{_f(*cfg.wall_rgba)}"/>'
        )
    osz, oht = cfg.object_size, cfg.object_height
    for i, (r, c, ch) in enumerate(layout.objects):
        x, y = layout.cell_center(r, c)
        geoms.append(
            f'<geom name="obj_{ch}_{i}" type="box" pos="{_f(x, y, oht / 2)}" size="{_f(osz / 2, osz / 2, oht / 2)}" '
            f'rgba="{_f(*OBJECT_COLORS[ch], 1.0)}"/>'
        )
    gx, gy = layout.cell_center(*layout.goal)
    gr = cfg.goal_radius_visual
    # The goal is seen, never collided with: reaching it is the task, not an obstacle.
    geoms.append(
        f'<geom name="{GOAL_GEOM}" type="sphere" pos="{_f(gx, gy, gr)}" size="{_f(gr)}" '
        f'rgba="{_f(*cfg.goal_rgba)}" contype="0" conaffinity="0"/>'
    )
    rr = cfg.robot_radius
    cam_z = cfg.camera_height - rr  # camera pos is relative to the body frame at height rr
    custom = (
        f'<custom>\n    <numeric name="max_contact_points" data="{int(cfg.max_contacts)}"/>\n  </custom>\n  '
        if cfg.max_contacts > 0
        else ""
    )
    return f"""<mujoco model="sfjax_{layout.name}">
  <compiler angle="radian"/>
  <option timestep="{_f(cfg.timestep)}" integrator="implicitfast" gravity="0 0 0">
    <flag gravity="disable"/>
  </option>
  <asset>
    <!-- one material: mjx.ray indexes mat_rgba and fails inside jit when a model has none -->
    <material name="default" rgba="1 1 1 1"/>
  </asset>
  {custom}<default>
    <geom contype="1" conaffinity="1" condim="{cfg.contact_condim}" friction="0.6 0.005 0.0001" solref="0.02 1"/>
  </default>
  <worldbody>
    <light directional="true" pos="0 0 10" dir="0.3 0.5 -1"/>
    <geom name="{FLOOR_GEOM}" type="plane" pos="{_f(w / 2, h / 2, 0)}" size="{_f(w / 2 + 1, h / 2 + 1, 0.1)}"
          rgba="{_f(*cfg.floor_rgba)}" contype="0" conaffinity="0"/>
    {chr(10).join("    " + g for g in geoms).strip()}
    <body name="{ROBOT_BODY}" pos="0 0 {_f(rr)}">
      <joint name="x" type="slide" axis="1 0 0" damping="1"/>
      <joint name="y" type="slide" axis="0 1 0" damping="1"/>
      <joint name="yaw" type="hinge" axis="0 0 1" damping="0.5" armature="0.1"/>
      <geom name="robot" type="sphere" size="{_f(rr)}" mass="{_f(cfg.robot_mass)}" group="{ROBOT_GROUP}"
            margin="{_f(cfg.contact_margin)}" gap="{_f(cfg.contact_margin)}"
            rgba="0.8 0.1 0.1 1"/>
      <camera name="{CAMERA}" pos="{_f(cfg.camera_forward, 0, cam_z)}" xyaxes="0 -1 0 0 0 1" fovy="{_f(cfg.camera_fovy)}"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="vx" joint="x" kv="{_f(cfg.actuator_kv)}" ctrlrange="-5 5"/>
    <velocity name="vy" joint="y" kv="{_f(cfg.actuator_kv)}" ctrlrange="-5 5"/>
    <velocity name="wz" joint="yaw" kv="{_f(cfg.actuator_kv / 10)}" ctrlrange="-10 10"/>
  </actuator>
</mujoco>
"""
