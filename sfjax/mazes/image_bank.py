"""The paper's real-robot protocol: a maze backed by a recorded image bank (Sec. VI-B).

The paper trained the real robot "on pre-recorded images at every position and direction the
robot can reach (100 per position and direction, randomly perturbed pose)". Here:

    bank = record_bank(live_env, images_per_pose=100)      # from any MazeEnv (obs kind, noise)
    env = ImageBankEnv(layout, config)                     # records its bank on construction
    env = sfjax.make_env("map6", obs="depth", depth_noise="kinect", image_bank=100)   # the same

**Recording.** For every free cell reachable from the layout's start cells and each of the four
lattice headings (0, 90, 180, 270 deg: the headings of ``robot.snap`` / ``astar``), ``M =
images_per_pose`` frames are rendered with the live env's own ``frame(data, rng)`` (so the
Kinect noise model, the renderer and the obs kind are exactly the live env's) at poses drawn
around the lattice pose: ``(x, y, yaw) = (cell centre, h * 90 deg) + N(0, diag(sx, sx, syaw))``.
Defaults ``sx = 0.05 m``, ``syaw = 0.05 rad``: the robot's own per-action target noise
(``RobotConfig.target_noise_xy/_yaw``) and start jitter (``EnvConfig.start_noise_xy/_yaw``).
Measured under A* on map6 in the live MJX env, poses after an action deviate from their lattice
pose by std 0.046 m in x and y and 0.049 rad in yaw (64 envs x 60 steps; the controller tracks
the noisy target, so the target noise dominates), so the bank's views spread like the live env's. Each frame has its
own key, ``jax.random.split(PRNGKey(seed), cells * 4 * M)`` in (cell, heading, image) order and
split into (pose key, frame key), so a bank depends only on the seed, never on the batch size
(up to float rounding: vmaps of other sizes may fuse differently).
Recording is one jitted ``lax.map`` over chunks of ``batch_size`` vmapped renders: fast on a GPU
and bounded in memory (the frames, plus one chunk's work).

**Memory.** ``cells * 4 * M * H * W * C * itemsize`` bytes: depth is stored as float16 by default
(``bank_dtype``; its step, 0.002-0.004 m at 2-8 m, is far below the Kinect's own quantisation of
about 0.05 m at 4 m), gray / RGB as uint8. Map6 (35 reachable cells, goal included) at 64x64 with
M = 100: depth 115 MB in float16 (229 MB in float32), gray 57 MB, RGB 172 MB. The bank is a
constant of every jitted program that closes over the env: with jax's default constant handling
it is embedded in each executable (about 2 s more compile per program on CPU at 115 MB, and one
device copy per executable); ``JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS=True`` passes it as an argument
instead.

**Dynamics** (``ImageBankEnv``): the true lattice model of ``astar.transition``. A state is (cell,
heading); 0 stand still, 1 turn left (h+1), 2 turn right (h-1), 3 forward one cell; forward into a
wall, an object or off the grid is a collision: the robot stays and pays the collision penalty.
Rewards, the goal test (``|cell centre - goal centre| < goal_radius``), the step limit
(``state.finish_step``) and the next-step auto-reset (``wrappers.AutoReset``) are MazeEnv's. The
observation frame of (cell, h) is ``bank.frames[cell, h, j]`` with ``j`` uniform per step (a fresh
draw also when standing still); frames stack as in MazeEnv. ``info['pose']`` is the lattice pose
(cell centre, h * 90 deg), so ``rollout.astar_policy`` replans as usual. ``state.data`` is a
``BankPose(cell, heading)`` of int32 scalars. Random starts draw the start cell and heading with
exactly ``MazeEnv.sample_pose``'s keys, so the same rng gives the same start (cell, heading) as the
live env (without its jitter).
"""

from __future__ import annotations

import collections

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sfjax.mazes import astar, base, checks, robot as robot_lib
from sfjax.mazes.env import BANK_DTYPES, EnvConfig, MazeEnv  # BANK_DTYPES: storage of depth banks
from sfjax.mazes.layout import Layout
from sfjax.mazes.state import Moved, State, finish_step, first_state

RECORD_BATCH = 256  # frames rendered per vmapped chunk while recording


@struct.dataclass
class BankPose:
    """``ImageBankEnv``'s ``state.data``: a lattice pose."""

    cell: jax.Array  # int32, index into the bank's cells (``ImageBank.cell_rc``)
    heading: jax.Array  # int32, 0 east, 1 north, 2 west, 3 south


@struct.dataclass
class ImageBank:
    """Recorded frames and where they were taken.

    ``frames`` [cells, 4, M, H, W, C] (depth float16/32 metres, gray/RGB uint8); ``poses`` float32
    [cells, 4, M, 3] the perturbed (x, y, yaw) each frame was rendered at; ``cell_rc`` int32
    [cells, 2] the (row, col) of each cell (row-major order); ``rc_to_cell`` int32 [H, W] the
    inverse (-1 where a cell is not in the bank: blocked or unreachable).
    """

    frames: jax.Array
    poses: jax.Array
    cell_rc: np.ndarray
    rc_to_cell: np.ndarray

    @property
    def num_cells(self) -> int:
        return int(self.frames.shape[0])

    @property
    def images_per_pose(self) -> int:
        return int(self.frames.shape[2])

    @property
    def nbytes(self) -> int:
        return int(self.frames.size) * self.frames.dtype.itemsize


def reachable_cells(lay: Layout) -> np.ndarray:
    """bool [H, W]: free cells 4-connected (through free cells) to a start cell, starts included."""
    free = lay.free
    seen = lay.starts & free
    queue = collections.deque(map(tuple, np.argwhere(seen)))
    h, w = free.shape
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and free[rr, cc] and not seen[rr, cc]:
                seen[rr, cc] = True
                queue.append((rr, cc))
    return seen


def lattice_poses(lay: Layout, cell_rc: np.ndarray) -> np.ndarray:
    """float32 [cells, 4, 3]: (cell centre x, y, h * 90 deg) for every cell and heading."""
    x, y = lay.cell_center(cell_rc[:, 0].astype(np.float64), cell_rc[:, 1].astype(np.float64))
    yaw = np.arange(4) * (np.pi / 2)
    out = np.empty((len(cell_rc), 4, 3), np.float32)
    out[..., 0], out[..., 1], out[..., 2] = x[:, None], y[:, None], yaw[None, :]
    return out


def record_bank(
    env: MazeEnv,
    images_per_pose: int = 100,
    noise_xy: float = 0.05,
    noise_yaw: float = 0.05,
    seed: int = 0,
    dtype: str = "float16",
    batch_size: int = RECORD_BATCH,
) -> ImageBank:
    """Record ``images_per_pose`` frames per reachable (cell, heading) of ``env`` (see the module doc).

    ``env``: a live ``MazeEnv`` (any obs kind, renderer and depth noise); ``noise_xy`` (m) and
    ``noise_yaw`` (rad): Gaussian std of the pose perturbation (0: every frame at the lattice
    pose); ``dtype``: storage of depth frames (``float16`` | ``float32``); ``batch_size``: frames per
    vmapped chunk (memory bound while recording; the result does not depend on it).
    """
    if int(images_per_pose) < 1:
        raise ValueError(f"image bank: images_per_pose must be >= 1, got {images_per_pose!r}")
    if dtype not in BANK_DTYPES:
        raise ValueError(f"image bank: bank_dtype={dtype!r} is not one of {', '.join(BANK_DTYPES)}")
    lay = env.layout
    cell_rc = np.argwhere(reachable_cells(lay)).astype(np.int32)
    rc_to_cell = np.full(lay.shape, -1, np.int32)
    rc_to_cell[cell_rc[:, 0], cell_rc[:, 1]] = np.arange(len(cell_rc), dtype=np.int32)
    m = int(images_per_pose)
    n_cells = len(cell_rc)
    n = n_cells * 4 * m
    centre = np.repeat(lattice_poses(lay, cell_rc).reshape(-1, 3), m, axis=0)  # [n, 3]
    std = np.array([noise_xy, noise_xy, noise_yaw], np.float32)
    store = jnp.dtype(dtype) if env.config.obs == "depth" else env.obs_dtype

    def one(args):
        key, p0 = args
        k_pose, k_frame = jax.random.split(key)
        pose = p0 + jax.random.normal(k_pose, (3,)) * std
        return env.frame(env._place(pose), k_frame).astype(store), pose

    @jax.jit
    def run(key):
        keys = jax.random.split(key, n)
        return jax.lax.map(one, (keys, jnp.asarray(centre)), batch_size=max(1, min(int(batch_size), n)))

    frames, poses = run(jax.random.PRNGKey(int(seed)))
    return ImageBank(
        frames=frames.reshape(n_cells, 4, m, *env.frame_shape),
        poses=poses.reshape(n_cells, 4, m, 3),
        cell_rc=cell_rc,
        rc_to_cell=rc_to_cell,
    )


class ImageBankEnv(base.Env):
    """A maze on the (cell, heading) lattice that observes recorded frames; ``MazeEnv``'s interface.

    Public: ``reset(rng, pose=None)``, ``step(state, action)``, ``render(state)`` (noise-free live
    render of the lattice pose), ``frame(data, rng)``, ``sample_pose(rng)``, ``lattice_pose(data)``,
    ``num_actions``, ``channels``, ``frame_shape``, ``observation_shape``, ``obs_dtype``,
    ``step_limit``, ``layout``, ``config``; ``bank`` (the ImageBank) and ``live`` (the MazeEnv that
    recorded it). ``cfg.image_bank`` images per (cell, heading) are recorded on construction with
    ``cfg.bank_noise_xy``, ``cfg.bank_noise_yaw``, ``cfg.bank_seed`` and ``cfg.bank_dtype``, unless a
    ``bank`` recorded for this layout and frame shape is given.
    """

    num_actions = robot_lib.NUM_ACTIONS

    def __init__(self, lay: Layout, cfg: EnvConfig, bank: ImageBank | None = None, live: MazeEnv | None = None):
        cfg.validate()
        if bank is None and cfg.image_bank < 1:
            raise ValueError(
                f"env config: image_bank must be >= 1 for an ImageBankEnv (images per cell and heading), "
                f"got {cfg.image_bank!r}"
            )
        self.layout, self.config = lay, cfg
        self.live = MazeEnv(lay, cfg) if live is None else live
        self.channels = self.live.channels
        if bank is None:
            bank = record_bank(
                self.live, cfg.image_bank, cfg.bank_noise_xy, cfg.bank_noise_yaw, cfg.bank_seed, cfg.bank_dtype
            )
        if tuple(bank.frames.shape[1:2]) != (4,) or tuple(bank.frames.shape[3:]) != self.frame_shape:
            raise ValueError(
                f"image bank frames {tuple(bank.frames.shape)} do not fit [cells, 4, M, *{self.frame_shape}]"
            )
        if tuple(bank.rc_to_cell.shape) != tuple(lay.shape):
            raise ValueError(f"image bank of a {bank.rc_to_cell.shape} grid, layout {lay.name!r} is {lay.shape}")
        self.bank = bank
        cell_rc, rc_to_cell = np.asarray(bank.cell_rc), np.asarray(bank.rc_to_cell)
        h, w = lay.shape
        blocked = lay.blocked
        n_cells = len(cell_rc)
        nxt = np.tile(np.arange(n_cells, dtype=np.int32)[:, None], (1, 4))
        coll = np.zeros((n_cells, 4), bool)
        for i, (r, c) in enumerate(cell_rc):
            for hd in range(4):
                rr, cc = r + astar.DROW[hd], c + astar.DCOL[hd]
                if 0 <= rr < h and 0 <= cc < w and not blocked[rr, cc]:
                    if rc_to_cell[rr, cc] < 0:
                        raise ValueError(
                            f"image bank lacks free cell ({rr}, {cc}), a neighbour of bank cell ({r}, {c})"
                        )
                    nxt[i, hd] = rc_to_cell[rr, cc]
                else:
                    coll[i, hd] = True
        starts = np.argwhere(lay.starts)  # the order of MazeEnv's start list: same draws, same cells
        start_cells = rc_to_cell[starts[:, 0], starts[:, 1]]
        if (start_cells < 0).any():
            raise ValueError(f"image bank lacks start cells of layout {lay.name!r}")
        self._next, self._collides = nxt, coll
        self._start_cells = start_cells.astype(np.int32)
        self._cell_xy = lattice_poses(lay, cell_rc)[:, 0, :2]
        self._goal_xy = np.array(lay.cell_center(*lay.goal), np.float32)

    # ---- static descriptions -------------------------------------------------------------
    # ---- lattice -------------------------------------------------------------------------
    def lattice_pose(self, data: BankPose):
        """float32 [3]: (cell centre x, y, heading * 90 deg)."""
        xy = jnp.asarray(self._cell_xy)[data.cell]
        return jnp.concatenate([xy, (data.heading.astype(jnp.float32) * robot_lib.HALF_PI)[None]])

    def snap(self, pose) -> BankPose:
        """The lattice pose of a world (x, y, yaw): ``astar.pose_to_state``, then the bank cell."""
        row, col, h = astar.pose_to_state(self.layout, pose)
        return BankPose(cell=jnp.asarray(self.bank.rc_to_cell)[row, col], heading=h)

    def sample_start(self, rng) -> BankPose:
        """A uniformly random start cell and heading, drawn with MazeEnv.sample_pose's keys."""
        k_cell, k_head, _ = jax.random.split(rng, 3)
        i = jax.random.randint(k_cell, (), 0, self._start_cells.shape[0])
        h = jax.random.randint(k_head, (), 0, 4).astype(jnp.int32)
        return BankPose(cell=jnp.asarray(self._start_cells)[i], heading=h)

    def sample_pose(self, rng):
        """The (x, y, yaw) of a random start (lattice pose: no jitter)."""
        return self.lattice_pose(self.sample_start(rng))

    def frame(self, data: BankPose, rng):
        """A frame [H, W, C] of (cell, heading): one of its M recordings, uniformly at random."""
        j = jax.random.randint(rng, (), 0, self.bank.frames.shape[2])
        return self.bank.frames[data.cell, data.heading, j].astype(self.obs_dtype)

    def render(self, state: State):
        """(rgb uint8 [H, W, 3], depth float32 [H, W]): the live env's noise-free view of the lattice pose."""
        return self.live._render(self.live._place(self.lattice_pose(state.data)))

    # ---- dynamics ------------------------------------------------------------------------
    def reset(self, rng, pose=None) -> State:
        """A new episode at a random start, or at the lattice pose of an explicit (x, y, yaw)
        (3 finite numbers in a bank cell: checked when the pose is concrete, not under jit/vmap)."""
        rng, k_pose, k_frame = jax.random.split(rng, 3)
        if pose is None:
            data = self.sample_start(k_pose)
        else:
            self.check_pose(pose)
            data = self.snap(jnp.asarray(pose, jnp.float32))
        pose = self.lattice_pose(data)
        return first_state(self, data, pose, rng, k_frame)

    def check_pose(self, pose) -> None:
        """``base.Env.check_pose``, and the pose's cell must be in the bank."""
        super().check_pose(pose)
        try:
            p = np.asarray(pose, np.float64)
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            return
        h, w = self.layout.shape
        row, col = int(np.floor(h - p[1])), int(np.floor(p[0]))
        if not (0 <= row < h and 0 <= col < w) or self.bank.rc_to_cell[row, col] < 0:
            raise ValueError(f"pose {tuple(p)} is in cell ({row}, {col}), not a reachable free cell of the image bank")

    def step(self, state: State, action) -> State:
        """One action, checked as ``MazeEnv.step``'s (a traced one outside 0-3 stands still). A
        done state keeps stepping: ``wrappers.AutoReset`` starts the next episode."""
        return finish_step(self, state, self.move(state, action))

    def move(self, state: State, action) -> Moved:
        """The action on the lattice, before the step's rules (``state.finish_step``)."""
        action = checks.action_index(action)
        rng, _k_act, k_frame, k_reset = jax.random.split(state.info["rng"], 4)  # MazeEnv's split
        cell, h = state.data.cell, state.data.heading
        forward = action == robot_lib.FORWARD
        collided = forward & jnp.asarray(self._collides)[cell, h]
        cell = jnp.where(forward, jnp.asarray(self._next)[cell, h], cell)
        h = jnp.where(action == robot_lib.LEFT, h + 1, jnp.where(action == robot_lib.RIGHT, h - 1, h)) % 4
        data = BankPose(cell=cell.astype(jnp.int32), heading=h.astype(jnp.int32))
        return Moved(data, self.lattice_pose(data), collided, rng, k_frame, k_reset)

    def fresh_start(self, rng):
        """(data, pose) of a new episode's random start."""
        new = self.sample_start(rng)
        return new, self.lattice_pose(new)
