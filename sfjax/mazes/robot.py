"""The four discrete actions executed as continuous differential-drive motion over MJX substeps.

An action sets a target pose on the grid lattice (the nearest cell centre and the nearest multiple
of 90 deg, then +-90 deg or 1 m ahead), perturbed by Gaussian control noise; the controller then
drives towards it for ``substeps`` physics steps. Velocity is commanded only along the heading (the
differential-drive constraint: wheels do not slide sideways) and capped at the Pioneer 3-DX's
speeds. Because every target is re-anchored on the lattice, noise makes poses and views continuous
without letting the robot drift off the grid over a 500-step episode (the paper's A* "with the true
model" and its (cell, heading) actions stay meaningful). ``stand still`` commands zero velocity.
On the first impact of an action the motors stop (a bumper reflex): with 0.1 s substeps MuJoCo's
contacts are soft (time constant >= 2 timesteps) and a base that kept pushing would sink deep
into the wall.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from mujoco import mjx

STAND, LEFT, RIGHT, FORWARD = 0, 1, 2, 3
NUM_ACTIONS = 4
ACTION_NAMES = ("stand_still", "turn_left", "turn_right", "forward")
HALF_PI = jnp.pi / 2


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    substeps: int = 10  # physics steps per action; with timestep 0.1 s an action takes 1 s
    v_max: float = 1.2  # m/s, Pioneer 3-DX top speed
    w_max: float = 5.2  # rad/s, Pioneer 3-DX top turn rate (300 deg/s)
    target_noise_xy: float = 0.05  # m, std of the commanded displacement (per axis)
    target_noise_yaw: float = 0.05  # rad (~3 deg), std of the commanded turn
    cmd_noise_v: float = 0.02  # m/s, std of velocity noise on every substep
    cmd_noise_w: float = 0.02  # rad/s


def wrap_angle(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def snap(pose):
    """Nearest lattice pose: cell centre and heading index (0 east, 1 north, 2 west, 3 south)."""
    x, y, yaw = pose[0], pose[1], pose[2]
    h = jnp.round(yaw / HALF_PI).astype(jnp.int32) % 4
    return jnp.floor(x) + 0.5, jnp.floor(y) + 0.5, h


def lattice_target(pose, action):
    """Noise-free target pose (x, y, yaw) of an action from the current continuous pose."""
    cx, cy, h = snap(pose)
    h_new = jnp.where(action == LEFT, h + 1, jnp.where(action == RIGHT, h - 1, h)) % 4
    yaw = h_new.astype(jnp.float32) * HALF_PI
    fwd = (action == FORWARD).astype(jnp.float32)
    tx = cx + fwd * jnp.cos(yaw)
    ty = cy + fwd * jnp.sin(yaw)
    # Stand still keeps the current pose exactly: no re-centring, no motion.
    still = action == STAND
    return jnp.stack(
        [
            jnp.where(still, pose[0], tx),
            jnp.where(still, pose[1], ty),
            jnp.where(still, pose[2], pose[2] + wrap_angle(yaw - pose[2])),
        ]
    )


def command(pose, target, steps_left, dt, cfg: RobotConfig):
    """(v, w): reach the target in the remaining time, heading along the way, within speed caps."""
    dx, dy = target[0] - pose[0], target[1] - pose[1]
    dist = jnp.hypot(dx, dy)
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    along = dx * c + dy * s
    # Far from the target and ahead of it: steer at it (corrects sideways error); near: final yaw.
    aim = jnp.where((dist > 0.25) & (along > 0), jnp.arctan2(dy, dx), target[2])
    t_left = steps_left * dt
    v = jnp.clip(along / t_left, -cfg.v_max, cfg.v_max)
    w = jnp.clip(wrap_angle(aim - pose[2]) / t_left, -cfg.w_max, cfg.w_max)
    return v, w


def pose_of(data: mjx.Data):
    """(x, y, yaw) from the planar joints."""
    return data.qpos[:3]


IMPACT_SPEED = 0.05  # m/s: slower approach into a contact is resting, not colliding


def contacts(data: mjx.Data):
    return data._impl.contact if hasattr(data, "_impl") else data.contact


def impact(data: mjx.Data, robot_geom: int, dt):
    """Does the robot drive into something within this substep? Read from MJX contacts.

    The robot's collider has a detection margin (contacts are listed from ``margin`` metres away,
    with no force until they touch, since ``gap == margin``), so each contact's ``dist`` and normal
    tell whether the current velocity closes the gap within ``dt``: that is the bumper hitting.
    Deciding one substep ahead matters because contacts are soft at 0.1 s substeps: a base
    detected only once inside a wall sinks 0.1-0.2 m into it before it stops. Only robot-vs-static
    pairs exist (static geoms share the world body; floor and goal have no contact type). Turning on
    the spot next to a wall, or being pushed back out of one, is not a collision.
    """
    con = contacts(data)
    if con.dist.shape[0] == 0:
        return jnp.array(False)
    normal = con.frame[:, 0, :2]  # points from geom1 to geom2
    sign = jnp.where(con.geom1 == robot_geom, 1.0, -1.0)
    approach = sign * (normal @ data.qvel[:2])
    return jnp.any((con.dist - approach * dt < 0) & (approach > IMPACT_SPEED))


def execute(model: mjx.Model, data: mjx.Data, action, rng, cfg: RobotConfig, robot_geom: int):
    """Run one discrete action over ``cfg.substeps`` MJX steps. Returns (data, collided)."""
    k_target, k_cmd = jax.random.split(rng)
    pose0 = pose_of(data)
    target = lattice_target(pose0, action)
    moving = action != STAND
    noise = jax.random.normal(k_target, (3,)) * jnp.array(
        [cfg.target_noise_xy, cfg.target_noise_xy, cfg.target_noise_yaw]
    )
    target = target + jnp.where(moving, noise, 0.0)
    cmd_noise = jax.random.normal(k_cmd, (cfg.substeps, 2)) * jnp.array([cfg.cmd_noise_v, cfg.cmd_noise_w])
    dt = model.opt.timestep

    def substep(carry, xs):
        d, hit = carry
        i, eps = xs
        pose = pose_of(d)
        v, w = command(pose, target, cfg.substeps - i, dt, cfg)
        v = jnp.where(moving, v + eps[0], 0.0)
        w = jnp.where(moving, w + eps[1], 0.0)
        ctrl = jnp.stack([v * jnp.cos(pose[2]), v * jnp.sin(pose[2]), w])
        # Bumper reflex: on impact the motors stop for the rest of the action.
        hit = hit | impact(d, robot_geom, dt)
        ctrl = jnp.where(hit, 0.0, ctrl)
        d = mjx.step(model, d.replace(ctrl=ctrl))
        return (d, hit), None

    (data, hit), _ = jax.lax.scan(substep, (data, jnp.array(False)), (jnp.arange(cfg.substeps), cmd_noise))
    return data, hit
