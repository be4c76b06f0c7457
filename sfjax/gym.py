"""Gymnasium adapters of the maze envs (``pip install 'sfjax[gym]'``; ``import sfjax`` does not need it).

    import gymnasium, sfjax.gym
    env = sfjax.gym.GymEnv("map1", image_size=32)            # any make_env key, or an sfjax env
    obs, info = env.reset(seed=0)                             # obs: numpy [H, W, C * frame_stack]
    obs, reward, terminated, truncated, info = env.step(3)    # 0 stand, 1 left, 2 right, 3 forward
    env = gymnasium.make("sfjax/Map1-v0", render_mode="rgb_array")    # a registered map
    envs = sfjax.gym.GymVectorEnv("map1", num_envs=8)         # the batched env, next-step autoreset

``terminated`` is the goal (``info['success']``), ``truncated`` the step limit (``info['truncated']``):
the paper's episodes end at one or the other. ``GymEnv`` jits the env's ``reset`` and ``step`` once
per instance (``render`` at its first call); ``GymVectorEnv`` jits ``wrappers.batched(env)``'s, whose
``AutoReset`` is Gymnasium's "next-step" autoreset (``AutoresetMode.NEXT_STEP``): the step after an
episode's end ignores that env's action and returns the new episode's first observation, reward 0,
``terminated`` and ``truncated`` False and ``info['reset']`` True.

Ids ``sfjax/<Map>-v0`` are registered for every layout of ``sfjax.registered()`` (``map1`` ->
``sfjax/Map1-v0``, ``map1_goal2`` -> ``sfjax/Map1Goal2-v0``) when this module is imported, with
``gymnasium.make_vec(id, num_envs, vectorization_mode="vector_entry_point")`` building a
``GymVectorEnv``.
"""

from __future__ import annotations

from typing import Any

try:
    import gymnasium
    from gymnasium import spaces
    from gymnasium.vector import AutoresetMode, VectorEnv
    from gymnasium.vector.utils import batch_space
except ImportError as e:  # pragma: no cover - the message is the point
    raise ImportError("sfjax.gym needs gymnasium: pip install 'sfjax[gym]' (or pip install gymnasium)") from e

import jax
import jax.numpy as jnp
import numpy as np

from sfjax.mazes import base, checks, layout as layout_lib, wrappers
from sfjax.mazes.make import make_env

RENDER_MODES = ["rgb_array"]
_SEED_HIGH = 2**31 - 1  # seeds drawn from np_random for PRNGKey


def sfjax_env(map_or_env, make_env_kwargs: dict) -> base.Env:
    """An unbatched sfjax env: ``make_env(map_or_env, **make_env_kwargs)``, or ``map_or_env`` itself
    where it is an env already (then without keyword arguments)."""
    if isinstance(map_or_env, wrappers.VmapEnv):
        raise ValueError("a batched env (VmapEnv) is not one env: pass the env under it, or use GymVectorEnv")
    if isinstance(map_or_env, base.Env):
        if make_env_kwargs:
            raise ValueError(f"make_env keys {sorted(make_env_kwargs)} given with a built env: pass a map name instead")
        return map_or_env
    return make_env(map_or_env, **make_env_kwargs)


def observation_space(env: base.Env) -> spaces.Box:
    """One env's observation: uint8 in [0, 255] (gray, RGB), or float32 metres >= 0 (depth; 0 = no return)."""
    shape = tuple(env.observation_size)
    if np.dtype(env.obs_dtype) == np.uint8:
        return spaces.Box(0, 255, shape, np.uint8)
    return spaces.Box(0.0, np.inf, shape, np.dtype(env.obs_dtype))


def _metadata(env: base.Env, **extra) -> dict[str, Any]:
    seconds = env.config.robot.substeps * env.config.world.timestep  # one action's physics time
    return {"render_modes": list(RENDER_MODES), "render_fps": 1.0 / seconds, **extra}


def _check_render_mode(render_mode):
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode={render_mode!r} is not one of None, {', '.join(map(repr, RENDER_MODES))}")


def _check_options(options):
    if options:
        raise ValueError(f"reset options {sorted(options)} are not supported (GymEnv takes 'pose', GymVectorEnv none)")


def _check_reset(env, what: str):
    if env.state is None:
        raise gymnasium.error.ResetNeeded(f"call reset() before {what}()")


def _no_render(env) -> bool:
    """True (after a warning) where ``render_mode`` is None, as Gymnasium's envs do."""
    if env.render_mode is None:
        name = type(env).__name__
        gymnasium.logger.warn(f"render() without a render_mode: {name}(..., render_mode='rgb_array') renders")
        return True
    _check_reset(env, "render")
    return False


def _key(seed: int) -> jax.Array:
    return jax.random.PRNGKey(int(seed))


class GymEnv(gymnasium.Env):
    """One maze env as a ``gymnasium.Env`` (see the module doc). ``self.env``: the sfjax env;
    ``self.state``: its current ``State`` (None before the first ``reset``)."""

    metadata = {"render_modes": list(RENDER_MODES)}  # the class's, read by gymnasium.make; render_fps per env

    def __init__(self, map_or_env="map1", render_mode: str | None = None, **make_env_kwargs):
        _check_render_mode(render_mode)
        self.env = sfjax_env(map_or_env, make_env_kwargs)
        self.render_mode = render_mode
        self.metadata = _metadata(self.env)
        self.observation_space = observation_space(self.env)
        self.action_space = spaces.Discrete(self.env.action_size)
        self._reset_fn = jax.jit(self.env.reset)
        self._step_fn = jax.jit(self.env.step)
        self._render_fn = jax.jit(lambda s: self.env.render(s)[0])
        self.state = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """A new episode; ``options={"pose": (x, y, yaw)}`` starts it there (checked first, as
        ``env.reset(rng, pose)`` checks it)."""
        super().reset(seed=seed)
        options = dict(options or {})
        pose = options.pop("pose", None)
        _check_options(options)
        key = _key(self.np_random.integers(0, _SEED_HIGH))
        if pose is None:
            self.state = self._reset_fn(key)
        else:
            self.env.check_pose(pose)
            self.state = self._reset_fn(key, np.asarray(pose, np.float32))
        obs, info = jax.device_get((self.state.obs, self.state.info))
        return np.array(obs), _info(info)

    def step(self, action):
        checks.check_action(action)  # concrete: refused by value here (inside jit it could not be)
        _check_reset(self, "step")
        self.state = self._step_fn(self.state, np.asarray(action, np.int32))
        s = self.state
        obs, reward, info = jax.device_get((s.obs, s.reward, s.info))
        return np.array(obs), float(reward), bool(info["success"]), bool(info["truncated"]), _info(info)

    def render(self):
        """The noise-free first-person RGB frame (uint8 [H, W, 3]) where render_mode='rgb_array'."""
        return None if _no_render(self) else np.array(self._render_fn(self.state))


def _info(info: dict) -> dict:
    """The gymnasium info of a (host) State.info: fresh numpy data, without the key."""
    return {k: np.array(v) for k, v in info.items() if k != "rng"}


class GymVectorEnv(VectorEnv):
    """``num_envs`` maze envs as a ``gymnasium.vector.VectorEnv`` over ``wrappers.batched(env)``,
    next-step autoreset (see the module doc). Infos hold one array a key (pose, collided, success,
    truncated, steps, reset) with Gymnasium's ``_key`` masks (every env reports every key)."""

    metadata = {"render_modes": list(RENDER_MODES), "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, map_or_env="map1", num_envs: int = 1, render_mode: str | None = None, **make_env_kwargs):
        _check_render_mode(render_mode)
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self.env = sfjax_env(map_or_env, make_env_kwargs)
        self.venv = wrappers.batched(self.env)
        self.num_envs = int(num_envs)
        self.render_mode = render_mode
        self.metadata = _metadata(self.env, autoreset_mode=AutoresetMode.NEXT_STEP)
        self.single_observation_space = observation_space(self.env)
        self.single_action_space = spaces.Discrete(self.env.action_size)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._reset_fn = jax.jit(self.venv.reset)
        self._step_fn = jax.jit(self.venv.step)
        self._render_fn = jax.jit(lambda s: self.venv.render(s)[0])
        self.state = None

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        """Every env anew. ``seed``: an int (env i gets seed + i, as SyncVectorEnv's), a list of
        num_envs ints, or None (seeds from ``np_random``)."""
        _check_options(options)
        if seed is None or isinstance(seed, (int, np.integer)):
            super().reset(seed=seed)
            seeds = range(seed, seed + self.num_envs) if seed is not None else None
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset: {len(seeds)} seeds for {self.num_envs} envs")
            super().reset(seed=seeds[0])
        if seeds is None:
            seeds = self.np_random.integers(0, _SEED_HIGH, self.num_envs)
        self.state = self._reset_fn(jnp.stack([_key(s) for s in seeds]))
        obs, info = jax.device_get((self.state.obs, self.state.info))
        return np.array(obs), self._infos(info)

    def step(self, actions):
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,):
            raise ValueError(f"actions: shape {actions.shape} is not ({self.num_envs},)")
        checks.check_action(actions)
        _check_reset(self, "step")
        self.state = self._step_fn(self.state, actions.astype(np.int32))
        s = self.state
        obs, reward, info = jax.device_get((s.obs, s.reward, s.info))
        terminated, truncated = np.array(info["success"]), np.array(info["truncated"])
        return np.array(obs), np.array(reward), terminated, truncated, self._infos(info)

    def render(self):
        """Every env's noise-free first-person RGB frame (a tuple of uint8 [H, W, 3])."""
        return None if _no_render(self) else tuple(np.array(self._render_fn(self.state)))

    def _infos(self, info: dict) -> dict:
        out = _info(info)
        for k in list(out):
            out[f"_{k}"] = np.ones(self.num_envs, bool)
        return out


def gym_id(name: str) -> str:
    """The Gymnasium id of a registered layout: ``map1`` -> ``sfjax/Map1-v0``."""
    return "sfjax/" + "".join(part.capitalize() for part in name.split("_")) + "-v0"


def register_envs() -> list[str]:
    """Register ``sfjax/<Map>-v0`` for every shipped layout (once); returns the ids."""
    ids = []
    for name in layout_lib.registered():
        env_id = gym_id(name)
        if env_id not in gymnasium.registry:
            gymnasium.register(
                env_id,
                entry_point=f"{__name__}:GymEnv",
                vector_entry_point=f"{__name__}:GymVectorEnv",
                kwargs={"map_or_env": name},
            )
        ids.append(env_id)
    return ids


register_envs()
