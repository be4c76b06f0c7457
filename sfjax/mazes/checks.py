"""Input rules of the maze package, checked where the data comes in, before any compile.

One function per source: ``problem(key, value)`` for a setting (a layout header's ``;@ key: value``
in ``layout.parse``, an ``EnvConfig`` field in ``EnvConfig.validate``), ``check_pose`` for
``reset(rng, pose)`` and ``action_index`` / ``check_action`` for ``step(state, action)``. Each
refusal is a ValueError of one line naming the key or argument, the problem and the valid range.

Traced values (inside ``jit`` / ``vmap``) cannot be checked by value: an action's dtype is still
checked (it is static), and ``action_index`` maps an out-of-range traced action to 0 (stand still);
a traced pose is used as given.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from sfjax import rules
from sfjax.rules import COUNT, NON_NEGATIVE, NUMBER, POSITIVE, OneOf, Range

NUM_ACTIONS = 4  # robot.NUM_ACTIONS: 0 stand still, 1 turn left, 2 turn right, 3 forward
ACTIONS = "integers 0-3: 0 stand still, 1 turn left, 2 turn right, 3 forward"
OBS_KINDS = ("gray", "rgb", "depth")


# The settings' rules, by (flat) key: EnvConfig, WorldConfig, RobotConfig and the layout header.
RULES = {
    "image_size": COUNT,
    "frame_stack": COUNT,
    "step_limit": COUNT,
    "solver_iterations": COUNT,
    "solver_ls_iterations": COUNT,
    "goal_radius": POSITIVE,
    "step_reward": NUMBER,
    "goal_reward": NUMBER,
    "collision_reward": NUMBER,
    "start_noise_xy": NON_NEGATIVE,
    "start_noise_yaw": NON_NEGATIVE,
    "obs": OneOf(OBS_KINDS),
    # world
    "wall_height": POSITIVE,
    "object_size": Range(low=0, high=1, open_low=True),  # m: a cube fits in its 1 m cell
    "object_height": POSITIVE,
    "goal_radius_visual": POSITIVE,
    "robot_radius": Range(low=0, high=0.5, open_low=True, open_high=True),  # m: fits in a cell
    "robot_mass": POSITIVE,
    "camera_height": POSITIVE,
    "camera_forward": NUMBER,
    "camera_fovy": Range(low=0, high=180, open_low=True, open_high=True),  # degrees
    "timestep": POSITIVE,
    "contact_condim": OneOf((1, 3, 4, 6)),  # MuJoCo's contact dimensions
    "contact_margin": NON_NEGATIVE,
    "max_contacts": Range(integer=True, low=0),
    "actuator_kv": POSITIVE,
    # robot
    "substeps": COUNT,
    "v_max": POSITIVE,
    "w_max": POSITIVE,
    "target_noise_xy": NON_NEGATIVE,
    "target_noise_yaw": NON_NEGATIVE,
    "cmd_noise_v": NON_NEGATIVE,
    "cmd_noise_w": NON_NEGATIVE,
}


def problem(key: str, value) -> str | None:
    """``"key: problem (valid: ...)"`` where ``value`` breaks ``RULES[key]``, else None."""
    return rules.problem(RULES, key, value)


def _concrete(x):
    """``x`` as a numpy array, or None where it is traced (inside jit / vmap)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def check_action(action) -> None:
    """Refuse an action (or a batch of them) that is not an integer in 0-3: by value where it is
    concrete, by dtype where it is traced."""
    a = _concrete(action)
    if a is None:
        if not jnp.issubdtype(jnp.result_type(action), jnp.integer):
            raise ValueError(f"action: dtype {jnp.result_type(action)} is not an integer dtype (valid: {ACTIONS})")
        return
    if a.dtype == bool or not np.issubdtype(a.dtype, np.integer):
        bad = a if a.ndim == 0 else a.reshape(-1)[0]
        raise ValueError(f"action: {bad.item()!r} ({a.dtype}) is not an integer (valid: {ACTIONS})")
    out = (a < 0) | (a >= NUM_ACTIONS)
    if out.any():
        i = np.argwhere(out)[0]
        where = f"action[{', '.join(map(str, i))}]" if a.ndim else "action"
        raise ValueError(f"{where}: {a[tuple(i)].item()} is out of range (valid: {ACTIONS})")


def action_index(action) -> jax.Array:
    """The int32 action of ``step(state, action)``: checked (``check_action``); a traced one
    outside 0-3 becomes 0 (stand still), never another motion."""
    check_action(action)
    a = jnp.asarray(action, jnp.int32)
    return jnp.where((a >= 0) & (a < NUM_ACTIONS), a, 0)


def check_pose(layout, pose, batched: bool = False) -> None:
    """Refuse an explicit start pose (``batched``: poses [N, 3]) that is not 3 finite numbers
    (x, y, yaw) in a free cell of ``layout``; a traced pose is not checked."""
    p = _concrete(pose)
    if p is None:
        return
    h, w = layout.shape
    valid = f"valid: 3 finite numbers (x, y, yaw) with 0 <= x < {w}, 0 < y <= {h}, not in a wall or object cell"
    want = "[N, 3]" if batched else "(3,)"
    if p.ndim != 1 + batched or p.shape[-1] != 3:
        raise ValueError(f"pose: shape {p.shape} is not {want} ({valid})")
    if p.dtype == bool or not np.issubdtype(p.dtype, np.number):
        raise ValueError(f"pose: dtype {p.dtype} is not numeric ({valid})")
    blocked = layout.blocked
    for i, (x, y, yaw) in enumerate(p.reshape(-1, 3).astype(np.float64)):
        where = f"pose[{i}]" if batched else "pose"
        shown = f"({x:g}, {y:g}, {yaw:g})"
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw)):
            raise ValueError(f"{where}: {shown} is not finite ({valid})")
        row, col = math.floor(h - y), math.floor(x)
        if not (0 <= row < h and 0 <= col < w):
            raise ValueError(f"{where}: {shown} is outside the {w} x {h} m map ({valid})")
        if blocked[row, col]:
            raise ValueError(
                f"{where}: {shown} is in cell ({row}, {col}), not a reachable free cell but a wall or object ({valid})"
            )
