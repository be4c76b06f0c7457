"""The env interface every maze env and wrapper shares, in the shape of Brax's / MuJoCo
Playground's ``Env``: pure ``reset(rng, ...)`` and ``step(state, action)`` on a ``State``, and
static sizes.

    env = sfjax.make_env("map1")
    env.observation_size    # (64, 64, 4): the observation's shape (image observations, as Playground's)
    env.action_size         # 4: discrete actions 0 stand, 1 left, 2 right, 3 forward
    wrappers.batched(env).unwrapped is env

``observation_shape`` and ``num_actions`` (the names the trainer reads) are the same numbers.
"""

from __future__ import annotations

import abc

from sfjax.mazes import checks, robot as robot_lib
from sfjax.mazes.state import ObservationSpec, State


class Env(ObservationSpec, abc.ABC):
    """A maze env: ``reset`` / ``step`` pure and jit / vmap-able; static data on the instance
    (``layout``, ``config``, ``channels``)."""

    num_actions = robot_lib.NUM_ACTIONS

    @abc.abstractmethod
    def reset(self, rng, pose=None) -> State:
        """A new episode from a PRNG key (at ``pose`` (x, y, yaw) where given)."""

    @abc.abstractmethod
    def step(self, state: State, action) -> State:
        """One action, an integer 0-3."""

    def check_pose(self, pose) -> None:
        """Refuse (ValueError) a concrete start pose that ``reset(rng, pose)`` would not take, as
        ``reset`` does where the pose is concrete (under jit it cannot)."""
        checks.check_pose(self.layout, pose)

    @property
    def observation_size(self) -> tuple[int, ...]:
        """The observation's shape (H, W, C * frame_stack), as Playground gives image observations."""
        return self.observation_shape

    @property
    def action_size(self) -> int:
        """The number of discrete actions (4)."""
        return self.num_actions

    @property
    def unwrapped(self) -> Env:
        return self


class Wrapper(Env):
    """Wraps an env: every attribute it does not define is the wrapped env's (``self.env``)."""

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        if name == "env":  # not set yet (unpickling, copy): no recursion
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self, rng, pose=None) -> State:
        return self.env.reset(rng, pose)

    def step(self, state: State, action) -> State:
        return self.env.step(state, action)

    def check_pose(self, pose) -> None:
        self.env.check_pose(pose)

    # The wrapped env's, not ObservationSpec's (a wrapper has no config of its own).
    frame_shape = property(lambda self: self.env.frame_shape)
    observation_shape = property(lambda self: self.env.observation_shape)
    obs_dtype = property(lambda self: self.env.obs_dtype)
    step_limit = property(lambda self: self.env.step_limit)
    num_actions = property(lambda self: self.env.num_actions)
    observation_size = property(lambda self: self.env.observation_size)
    action_size = property(lambda self: self.env.action_size)

    @property
    def unwrapped(self) -> Env:
        """The env under every wrapper."""
        return self.env.unwrapped

    @property
    def base(self) -> Env:
        """``unwrapped`` (the name the wrappers read)."""
        return self.unwrapped
