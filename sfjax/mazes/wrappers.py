"""Wrappers for training: a batch of environments with auto-reset (Brax style).

``AutoReset`` is the one place an episode's end starts the next; it has two rules:

* ``step`` resets on the *next* step (Gymnasium's "next-step" autoreset): the step that ends an
  episode returns its terminal observation with ``done`` (so a replay can store the terminal frame
  and learn the goal's reward on arriving there); the following step ignores its action, starts a
  new episode at a random start, and returns its first observation with ``info['reset'] = True``,
  reward 0 and ``done`` False. That transition (terminal frame -> first frame) is not experience:
  learners must drop it. Each step renders exactly one frame.
* ``step_keeping_final_frame`` resets in the same step and also returns the frame the step
  arrived at: a done step's state is already the new episode's start (data, obs and pose, steps
  0), while its reward, ``done``, metrics and success / truncated / collided flags describe the
  step that ended the episode. SF-RL's trainer steps its envs so, to keep every goal frame
  (``sfjax.agent.trainer``); it renders the reset's frame for every env, one more a step.

``VmapEnv`` maps ``reset`` / ``step`` (and ``step_keeping_final_frame``) over a leading batch axis.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sfjax.mazes import checks
from sfjax.mazes.base import Wrapper  # the wrappers' base (attributes delegate to the wrapped env)
from sfjax.mazes.state import State, finish_step


class AutoReset(Wrapper):
    def step(self, state: State, action) -> State:
        """Next-step reset: a done ``state`` starts a new episode here (its action is ignored), so
        the terminal frame is rendered and observed like any other and a step renders one frame."""
        env = self.base
        moved = env.move(state, action)
        resetting = state.done
        new_data, new_pose = env.fresh_start(moved.k_reset)
        keep = ~resetting
        out = finish_step(
            env,
            state,
            moved._replace(
                data=jax.tree.map(lambda a, b: jnp.where(resetting, a, b), new_data, moved.data),
                pose=jnp.where(resetting, new_pose, moved.pose),
                collided=moved.collided & keep,
            ),
        )
        frame = out.obs[..., -env.channels :]
        info = dict(
            out.info,
            success=out.info["success"] & keep,
            truncated=out.info["truncated"] & keep,
            steps=jnp.where(resetting, 0, out.info["steps"]),
            reset=resetting,
        )
        metrics = dict(
            episode_return=jnp.where(resetting, 0.0, out.metrics["episode_return"]),
            episode_steps=jnp.where(resetting, 0, out.metrics["episode_steps"]),
        )
        return out.replace(
            obs=jnp.where(resetting, jnp.concatenate([frame] * env.config.frame_stack, axis=-1), out.obs),
            reward=jnp.where(resetting, 0.0, out.reward),
            done=out.done & keep,
            info=info,
            metrics=metrics,
        )

    def step_keeping_final_frame(self, state: State, action, rng):
        """Same-step reset: (the state, the newest frame of the true s_{t+1}, the goal's frame at a
        terminal step). The env steps without reset, then a done one is replaced by ``reset(rng)``'s
        data, obs, pose and steps 0; reward, done, metrics and the flags stay the step's."""
        env = self.base
        nxt = env.step(state, action)
        fresh = env.reset(rng)
        done = nxt.done
        sel = lambda a, b: jnp.where(done, a, b)
        info = dict(
            nxt.info,
            pose=sel(fresh.info["pose"], nxt.info["pose"]),
            steps=jnp.where(done, 0, nxt.info["steps"]).astype(nxt.info["steps"].dtype),
        )
        out = nxt.replace(
            data=jax.tree_util.tree_map(sel, fresh.data, nxt.data), obs=sel(fresh.obs, nxt.obs), info=info
        )
        return out, nxt.obs[..., -env.channels :]


class VmapEnv(Wrapper):
    """reset(rngs [N, 2]) and step(states, actions [N]) over N environments. Concrete poses and
    actions are checked here as the env checks one (``sfjax.mazes.checks``): under vmap it cannot."""

    def reset(self, rng, pose=None) -> State:
        if pose is None:
            return jax.vmap(self.env.reset)(rng)
        checks.check_pose(self.base.layout, pose, batched=True)
        return jax.vmap(self.env.reset)(rng, pose)

    def step(self, state: State, action) -> State:
        checks.check_action(action)
        return jax.vmap(self.env.step)(state, action)

    def step_keeping_final_frame(self, state: State, action, rng):
        """``AutoReset.step_keeping_final_frame`` of every env; ``rng`` [N, 2], one key an env."""
        checks.check_action(action)
        return jax.vmap(self.env.step_keeping_final_frame)(state, action, rng)

    def render(self, state: State):
        return jax.vmap(self.env.render)(state)


def batched(env, auto_reset: bool = True) -> VmapEnv:
    """The training env: ``VmapEnv(AutoReset(env))``."""
    return VmapEnv(AutoReset(env) if auto_reset else env)
