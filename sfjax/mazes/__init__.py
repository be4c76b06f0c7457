"""Maze worlds on MuJoCo MJX: layouts, robot physics, ray-cast camera, env, A* planner."""

from sfjax.mazes import quiet_mjx  # noqa: F401  (first: mujoco.mjx without its missing-Warp notices)
from sfjax.mazes.base import Env, Wrapper
from sfjax.mazes.env import EnvConfig, MazeEnv, State, config_keys, make_config
from sfjax.mazes.make import make_env
from sfjax.mazes.layout import Layout, LayoutError, load, parse, registered
from sfjax.mazes.wrappers import AutoReset, VmapEnv, batched

__all__ = [
    "Env",
    "Wrapper",
    "EnvConfig",
    "MazeEnv",
    "State",
    "config_keys",
    "make_config",
    "make_env",
    "Layout",
    "LayoutError",
    "load",
    "parse",
    "registered",
    "AutoReset",
    "VmapEnv",
    "batched",
]
