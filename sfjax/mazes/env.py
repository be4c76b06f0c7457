"""MazeEnv: the paper's navigation task as a pure, jit/vmap-able environment (Brax style).

    env = sfjax.make_env("map3", obs="depth")     # any EnvConfig / WorldConfig / RobotConfig key
    state = env.reset(rng)                        # or env.reset(rng, pose=(x, y, yaw))
    state = env.step(state, action)               # action in {0 stand, 1 left, 2 right, 3 forward}
    rgb, depth = env.render(state)

Reward (Section V-A): -0.04 per step; +1 on the step that ends within ``goal_radius`` of the goal
cell's centre (replacing that step's -0.04); -0.96 more on a step whose physics had a contact.
So an n-step episode without collision returns 1 - 0.04 (n - 1), the paper's A* rows.
An episode ends at the goal (``info['success']``) or at the step limit (``info['truncated']``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from sfjax.mazes import camera, camera_columns, layout as layout_lib, robot as robot_lib, world as world_lib
from sfjax.mazes import base, checks, depth_noise as noise_lib
from sfjax.mazes.state import Moved, State, finish_step, first_state

OBS_KINDS = checks.OBS_KINDS
RENDERERS = ("fused", "columns", "mjx_ray")
DEPTH_NOISE = ("none", "kinect")
BANK_DTYPES = ("float16", "float32")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Task settings. Layout header keys (step_limit, wall_height, ...) override these defaults;
    keyword overrides to ``make_env`` override both."""

    image_size: int = 64  # the paper's 64x64 frames
    obs: str = "gray"  # gray (default: the paper's decoder outputs 4 channels) | rgb | depth
    frame_stack: int = 4  # the paper's history: s_t = the 4 most recent frames
    renderer: str = "columns"  # columns (default: 3.6x fused on an H200) | fused (same images, per-pixel box tests) | mjx_ray (reference)
    depth_noise: str = "none"  # none | kinect
    step_limit: int = 200  # maps set their own (Map1/2: 200, Map3/4: 500)
    goal_radius: float = 0.5  # m from the goal cell centre: the robot is inside the goal cell
    step_reward: float = -0.04
    goal_reward: float = 1.0
    collision_reward: float = -0.96
    start_noise_xy: float = 0.05  # m, start pose jitter around a cell centre
    start_noise_yaw: float = 0.05  # rad
    solver_iterations: int = 4
    # MJX's line search is a scan whose every step runs for every env under vmap (its early exit
    # is a select), so unused steps cost. It converged within 3 in every step measured (maps 1-5
    # and 7, 64 envs x 300 random steps on the CPU: poses equal to 8 steps' within 2e-6, the same
    # collisions); 4 keeps one spare and steps 80 envs 1.17x as fast as 8 on an H100
    # (docs/results/gpu_2026-12-23). Newton's iterations stay 4: 3 changes collision steps.
    solver_ls_iterations: int = 4
    # The real-robot protocol (Sec. VI-B; sfjax/mazes/image_bank.py): > 0 makes make_env return an
    # ImageBankEnv on the (cell, heading) lattice that observes image_bank frames per reachable
    # (cell, heading), recorded on construction from this live env at poses perturbed by
    # N(0, bank_noise_xy m / bank_noise_yaw rad) (the robot's own per-action noise), with keys from
    # PRNGKey(bank_seed); depth frames stored as bank_dtype. 0: live MJX physics and rendering.
    image_bank: int = 0
    bank_noise_xy: float = 0.05  # m
    bank_noise_yaw: float = 0.05  # rad
    bank_seed: int = 0
    bank_dtype: str = "float16"  # float16 | float32 (depth banks; gray / RGB are uint8)
    world: world_lib.WorldConfig = world_lib.WorldConfig()
    robot: robot_lib.RobotConfig = robot_lib.RobotConfig()
    kinect: noise_lib.KinectConfig = noise_lib.KinectConfig()

    def validate(self):
        for key, value, valid in (
            ("obs", self.obs, OBS_KINDS),
            ("renderer", self.renderer, RENDERERS),
            ("depth_noise", self.depth_noise, DEPTH_NOISE),
        ):
            if value not in valid:
                raise ValueError(f"env config: {key}={value!r} is not one of {', '.join(valid)}")
        if self.depth_noise != "none" and self.obs != "depth":
            raise ValueError(f"env config: depth_noise={self.depth_noise!r} needs obs='depth', got obs={self.obs!r}")
        for part in (self, self.world, self.robot):  # numbers: checks.RULES (the layout header's too)
            for f in dataclasses.fields(part):
                bad = checks.problem(f.name, getattr(part, f.name)) if f.name != "obs" else None
                if bad:
                    raise ValueError(f"env config: {bad}")
        for key in ("image_bank", "bank_seed"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"env config: {key} must be an integer, got {value!r}")
        if self.image_bank < 0:
            raise ValueError(
                f"env config: image_bank must be >= 0 (images per cell and heading; 0 = live rendering), "
                f"got {self.image_bank}"
            )
        for key in ("bank_noise_xy", "bank_noise_yaw"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not value >= 0:
                raise ValueError(f"env config: {key} must be a number >= 0, got {value!r}")
        if self.bank_dtype not in BANK_DTYPES:
            raise ValueError(f"env config: bank_dtype={self.bank_dtype!r} is not one of {', '.join(BANK_DTYPES)}")
        return self


_SUB = {"world": world_lib.WorldConfig, "robot": robot_lib.RobotConfig, "kinect": noise_lib.KinectConfig}


def config_keys() -> list[str]:
    """Every key ``make_env`` accepts (flat names; ``world.x`` dotted forms work too)."""
    top = [f.name for f in dataclasses.fields(EnvConfig) if f.name not in _SUB]
    return top + [f.name for cls in _SUB.values() for f in dataclasses.fields(cls)]


def make_config(lay: layout_lib.Layout | None = None, **overrides) -> EnvConfig:
    """EnvConfig from defaults, then the layout's header, then ``overrides`` (flat or dotted keys)."""
    top: dict[str, Any] = {}
    sub: dict[str, dict[str, Any]] = {k: {} for k in _SUB}
    owner = {f.name: k for k, cls in _SUB.items() for f in dataclasses.fields(cls)}
    top_names = {f.name for f in dataclasses.fields(EnvConfig)} - set(_SUB)
    layer = dict(lay.meta) if lay is not None else {}
    for k in ("name", "description", "obs"):
        layer.pop(k, None)  # descriptive, or a default the user chooses (see maps' obs header)
    for source, items in (("layout header", layer), ("override", overrides)):
        for key, value in items.items():
            name = key.split(".")[-1]
            if "." in key and key.split(".")[0] not in _SUB:
                raise ValueError(f"env {source}: unknown key {key!r}; groups: {', '.join(_SUB)}")
            if name in top_names:
                top[name] = value
            elif name in owner:
                sub[owner[name]][name] = value
            else:
                raise ValueError(f"env {source}: unknown key {key!r}; valid keys: {', '.join(config_keys())}")
    base = EnvConfig()
    cfg = dataclasses.replace(base, **top, **{k: dataclasses.replace(getattr(base, k), **v) for k, v in sub.items()})
    return cfg.validate()


class MazeEnv(base.Env):
    """A maze task; pure ``reset``/``step``. Static data (layout, model) lives on the instance."""

    def __init__(self, lay: layout_lib.Layout, cfg: EnvConfig):
        self.layout, self.config = lay, cfg
        self.mjcf = world_lib.build_mjcf(lay, cfg.world)
        mj_model = mujoco.MjModel.from_xml_string(self.mjcf)
        mj_model.opt.iterations = cfg.solver_iterations  # 3 DoF, a few contacts: few Newton steps do
        mj_model.opt.ls_iterations = cfg.solver_ls_iterations
        self.set_model(mj_model)
        starts = np.argwhere(lay.starts)
        self._start_xy = np.stack(lay.cell_center(starts[:, 0], starts[:, 1]), -1).astype(np.float32)
        self._goal_xy = np.array(lay.cell_center(*lay.goal), np.float32)
        self.channels = 3 if cfg.obs == "rgb" else 1

    def set_model(self, mj_model: mujoco.MjModel):
        """Use an edited MjModel (colours, sizes, contact flags, ...): the geoms it keeps and the
        names ``robot`` / ``egocentric`` must stay. Re-jit functions that closed over the env."""
        m = self.mj_model = mj_model
        self.mjx_model = mjx.put_model(m)
        self.robot_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, world_lib.ROBOT_BODY)
        self.robot_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "robot")
        self.camera_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, world_lib.CAMERA)
        if min(self.robot_body, self.robot_geom, self.camera_id) < 0:
            raise ValueError("model needs a body 'robot' with a geom 'robot' and a camera 'egocentric'")
        self.scene = camera.Scene.from_model(m, self.robot_body, strict=self.config.renderer != "mjx_ray")
        n = self.config.image_size
        self.rays = camera.pixel_rays(n, n, float(m.cam_fovy[self.camera_id]))
        cam_local = np.zeros(9)
        mujoco.mju_quat2Mat(cam_local, m.cam_quat[self.camera_id])
        self._cam_local_mat = cam_local.reshape(3, 3).astype(np.float32)
        self._cam_local_pos = m.cam_pos[self.camera_id].astype(np.float32)
        self._body_z = float(m.body_pos[self.robot_body, 2])
        if self.config.renderer == "columns":  # camera_pose: yaw only, lens height fixed
            cam_z = np.float32(self._body_z) + self._cam_local_pos[2]
            self.column_scene = camera_columns.ColumnScene.from_scene(
                self.scene, self.rays, n, n, float(cam_z), self._cam_local_mat[:, 1]
            )
        self._data0 = jax.jit(mjx.forward)(self.mjx_model, mjx.make_data(self.mjx_model))

    # ---- static descriptions -------------------------------------------------------------
    num_actions = robot_lib.NUM_ACTIONS

    # ---- camera --------------------------------------------------------------------------
    def camera_pose(self, data: mjx.Data):
        """World position [3] and camera-to-world rotation [3,3] from the planar pose."""
        x, y, yaw = data.qpos[0], data.qpos[1], data.qpos[2]
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        pos = jnp.stack([x, y, self._body_z]) + rz @ self._cam_local_pos
        return pos, rz @ self._cam_local_mat

    def cast(self, data: mjx.Data):
        """(depth [P], geom id [P]) with the configured caster."""
        return self._cast(data)[:2]

    def _cast(self, data: mjx.Data):
        """(depth, geom id, the caster's extra: the columns caster's face codes, else None)."""
        pos, mat = self.camera_pose(data)
        if self.config.renderer == "fused":
            return (*camera.cast_fused(self.scene, pos, mat, self.rays), None)
        if self.config.renderer == "columns":
            return camera_columns.cast_columns(self.column_scene, pos, mat)
        return (*camera.cast_mjx(self.mjx_model, data, pos, mat, self.rays, self.robot_body), None)

    def _shade(self, data, depth, gid, extra):
        """RGB [P, 3] in [0, 1] of a cast."""
        pos, mat = self.camera_pose(data)
        if self.config.renderer == "columns":
            return camera_columns.shade(self.column_scene, pos, mat, depth, gid, extra)
        return camera.shade(self.scene, pos, mat, self.rays, depth, gid)

    def _incidence_cosine(self, data, depth, gid, extra):
        pos, mat = self.camera_pose(data)
        normal = None
        if self.config.renderer == "columns":
            normal = camera_columns.normals(self.column_scene, pos, mat, depth, gid, extra)
        return camera.incidence_cosine(self.scene, pos, mat, self.rays, depth, gid, normal)

    def render(self, state: State):
        """(rgb uint8 [H, W, 3], depth float32 [H, W] metres, 0 = no return), noise-free."""
        return self._render(state.data)

    def _render(self, data):
        n = self.config.image_size
        depth, gid, extra = self._cast(data)
        rgb = self._shade(data, depth, gid, extra)
        return camera.to_uint8(rgb).reshape(n, n, 3), depth.reshape(n, n)

    def frame(self, data: mjx.Data, rng):
        """The observation frame [H, W, C] of the configured kind."""
        n, kind = self.config.image_size, self.config.obs
        depth, gid, extra = self._cast(data)
        if kind == "depth":
            if self.config.depth_noise == "kinect":
                cos = self._incidence_cosine(data, depth, gid, extra)
                depth = noise_lib.kinect(rng, depth.reshape(n, n), cos.reshape(n, n), self.config.kinect)
            return depth.reshape(n, n, 1).astype(jnp.float32)
        rgb = self._shade(data, depth, gid, extra)
        if kind == "gray":
            return camera.to_uint8(camera.to_gray(rgb)).reshape(n, n, 1)
        return camera.to_uint8(rgb).reshape(n, n, 3)

    # ---- dynamics ------------------------------------------------------------------------
    def sample_pose(self, rng):
        """A uniformly random start: a start cell, one of 4 headings, small Gaussian jitter."""
        k_cell, k_head, k_noise = jax.random.split(rng, 3)
        i = jax.random.randint(k_cell, (), 0, self._start_xy.shape[0])
        yaw = jax.random.randint(k_head, (), 0, 4).astype(jnp.float32) * robot_lib.HALF_PI
        noise = jax.random.normal(k_noise, (3,)) * jnp.array(
            [self.config.start_noise_xy, self.config.start_noise_xy, self.config.start_noise_yaw]
        )
        return jnp.concatenate([jnp.asarray(self._start_xy)[i], yaw[None]]) + noise

    def _place(self, pose):
        d = self._data0
        qpos = d.qpos.at[:3].set(pose)
        return d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel))

    def reset(self, rng, pose=None) -> State:
        """A new episode at a random start, or at an explicit (x, y, yaw): 3 finite numbers in a
        free cell, else ValueError (checked where the pose is concrete, not under jit / vmap)."""
        if pose is not None:
            self.check_pose(pose)
        rng, k_pose, k_frame = jax.random.split(rng, 3)
        pose = self.sample_pose(k_pose) if pose is None else jnp.asarray(pose, jnp.float32)
        data = self._place(pose)
        return first_state(self, data, pose, rng, k_frame)

    def step(self, state: State, action) -> State:
        """One action, an integer 0-3 (0 stand still, 1 turn left, 2 turn right, 3 forward). A
        concrete action outside 0-3, or not an integer, raises ValueError before any tracing; a
        traced one must have an integer dtype, and outside 0-3 it stands still (``checks.action_index``).
        A done state keeps stepping: ``wrappers.AutoReset`` starts the next episode."""
        return finish_step(self, state, self.move(state, action))

    def move(self, state: State, action) -> Moved:
        """The action's physics, before the step's rules (``state.finish_step``)."""
        action = checks.action_index(action)
        rng, k_act, k_frame, k_reset = jax.random.split(state.info["rng"], 4)
        data, collided = robot_lib.execute(
            self.mjx_model, state.data, action, k_act, self.config.robot, self.robot_geom
        )
        return Moved(data, robot_lib.pose_of(data), collided, rng, k_frame, k_reset)

    def fresh_start(self, rng):
        """(data, pose) of a new episode's random start."""
        pose = self.sample_pose(rng)
        return self._place(pose), pose
