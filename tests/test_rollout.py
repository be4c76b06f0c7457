"""The A* labelled-sample generator (supervised baseline data) and the Table 1 summary."""

import jax
import numpy as np
import pytest

from sfjax.mazes import astar, env as env_lib, layout, rollout

TINY = """######
#...G#
#.a..#
#....#
######"""


@pytest.mark.slow  # A* labels at real states of three maps
def test_labelled_samples_are_astar_decisions_at_real_states():
    lay = layout.parse(TINY, name="tiny")
    env = env_lib.MazeEnv(lay, env_lib.make_config(lay, image_size=16))
    obs, act = jax.jit(lambda k: rollout.labelled_samples(env, k, 30, num_envs=4))(jax.random.PRNGKey(0))
    assert obs.shape == (30, 16, 16, 4) and obs.dtype == np.uint8
    assert act.shape == (30,) and act.dtype == np.int32
    act = np.asarray(act)
    # A* never stands still away from the goal, and terminal states (nothing to decide) are dropped
    assert set(act.tolist()) <= {1, 2, 3} and len(set(act.tolist())) >= 2
    # the labels are the planner's greedy actions over (cell, heading): forward is the most common
    assert (act == 3).mean() > 0.3
    # all observations are real renders (not padding): they differ from each other
    assert len({np.asarray(o).tobytes() for o in obs}) > 20


def test_summary_has_the_table1_columns():
    stats = rollout.EpisodeStats(
        success=np.array([True, False]),
        reward=np.array([0.8, -8.0]),
        steps=np.array([6, 200]),
        collisions=np.array([0, 3]),
    )
    s = stats.summary()
    assert s["successes"] == 1 and s["episodes"] == 2
    assert s["reward_mean"] == np.mean([0.8, -8.0]) and s["steps_std"] == np.std([6, 200])
    assert astar.episode_reward(6) == 1 - 0.04 * 5
