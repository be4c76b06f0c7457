"""The Gymnasium adapters (sfjax.gym): Gymnasium's own env checker, the spaces, terminated at the
goal and truncated at the step limit, and the vector env's next-step autoreset. One tiny maze at
16x16; the single env and the vector env each compile one step program (module fixtures)."""

import pathlib
import re
import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

import sfjax.gym  # noqa: E402  (after the skip: gymnasium is an optional extra)
from gymnasium.utils.env_checker import check_env  # noqa: E402
from sfjax.mazes import layout, make_env  # noqa: E402

TINY = """#######
#..#.G#
#.a...#
#...#.#
#######"""  # tests/test_env.py's maze: (2, 5) is just south of the goal (1, 5)
NORTH = np.pi / 2
STEP_LIMIT = 4
# One worker (--dist loadgroup) builds the module's envs and compiles their programs once.
GYM_FNS = pytest.mark.xdist_group("gym_fns")


@pytest.fixture(scope="module")
def maze():
    return make_env(layout.parse(TINY, name="tiny"), image_size=16, step_limit=STEP_LIMIT)


@pytest.fixture(scope="module")
def env(maze):
    return sfjax.gym.GymEnv(maze, render_mode="rgb_array")


@pytest.fixture(scope="module")
def venv(maze):
    return sfjax.gym.GymVectorEnv(maze, num_envs=2)


@GYM_FNS
def test_spaces_are_the_sfjax_envs_sizes(maze, env, venv):
    assert env.observation_space == gymnasium.spaces.Box(0, 255, maze.observation_size, np.uint8)
    assert env.observation_space.shape == (16, 16, 4) and env.action_space == gymnasium.spaces.Discrete(4)
    assert maze.action_size == env.action_space.n
    assert venv.single_observation_space == env.observation_space and venv.single_action_space == env.action_space
    assert venv.observation_space.shape == (2, 16, 16, 4) and venv.observation_space.dtype == np.uint8
    assert venv.action_space == gymnasium.spaces.MultiDiscrete([4, 4])
    assert venv.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP


@GYM_FNS
def test_gymnasium_env_checker_passes(env):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # reset / step / render against Gymnasium's API; raises on a failure
    # its only remark: an env built without gymnasium.make has no spec to build other render modes from
    remarks = [str(w.message) for w in caught]
    assert all("not having a spec" in r for r in remarks), remarks
    frame = env.render()
    assert frame.shape == (16, 16, 3) and frame.dtype == np.uint8 and frame.std() > 0


@GYM_FNS
def test_terminated_at_the_goal_truncated_at_the_step_limit(env):
    obs, info = env.reset(seed=1, options={"pose": (5.5, 2.5, NORTH)})
    assert obs.shape == (16, 16, 4) and obs.dtype == np.uint8 and int(info["steps"]) == 0
    obs, reward, terminated, truncated, info = env.step(3)  # forward into the goal cell
    assert (terminated, truncated, reward) == (True, False, pytest.approx(1.0)) and bool(info["success"])
    env.reset(seed=1, options={"pose": (5.5, 2.5, NORTH)})
    ends = [env.step(0)[2:4] for _ in range(STEP_LIMIT)]  # stand still until the step limit
    assert ends == [(False, False)] * (STEP_LIMIT - 1) + [(False, True)]


@GYM_FNS
def test_bad_input_is_refused_before_compiling(env, maze):
    with pytest.raises(ValueError, match="action: 7 is out of range"):
        env.step(7)
    with pytest.raises(ValueError, match="not a reachable free cell"):
        env.reset(options={"pose": (0.5, 0.5, 0.0)})  # a wall
    with pytest.raises(ValueError, match="reset options \\['speed'\\] are not supported"):
        env.reset(options={"speed": 2})
    with pytest.raises(ValueError, match="make_env keys \\['image_size'\\] given with a built env"):
        sfjax.gym.GymEnv(maze, image_size=8)


@GYM_FNS
def test_vector_env_next_step_autoreset(venv):
    obs, info = venv.reset(seed=3)
    assert obs.shape == (2, 16, 16, 4) and obs.dtype == np.uint8 and info["steps"].tolist() == [0, 0]
    assert info["_steps"].tolist() == [True, True]
    for t in range(1, STEP_LIMIT + 1):  # standing still: both episodes end at the step limit
        obs, reward, terminated, truncated, info = venv.step(np.zeros(2, np.int64))
        assert obs.shape == (2, 16, 16, 4) and reward.shape == terminated.shape == truncated.shape == (2,)
        assert not terminated.any() and truncated.tolist() == [t == STEP_LIMIT] * 2
    np.testing.assert_allclose(reward, -0.04, atol=1e-6)
    # the next step ignores the actions and starts new episodes: reward 0, not done, first frame 4 times
    obs, reward, terminated, truncated, info = venv.step(np.array([3, 3]))
    assert reward.tolist() == [0.0, 0.0] and not terminated.any() and not truncated.any()
    assert info["reset"].tolist() == [True, True] and info["steps"].tolist() == [0, 0]
    assert all((obs[i, ..., k] == obs[i, ..., 0]).all() for i in range(2) for k in range(4))
    obs, reward, terminated, truncated, info = venv.step(np.array([1, 0]))  # and the episodes go on
    assert info["steps"].tolist() == [1, 1] and not info["reset"].any()
    with pytest.raises(ValueError, match="actions: shape \\(3,\\) is not \\(2,\\)"):
        venv.step(np.zeros(3, np.int64))


def test_map_ids_are_registered():
    for name in sfjax.registered():
        spec = gymnasium.spec(sfjax.gym.gym_id(name))
        assert spec.kwargs == {"map_or_env": name} and spec.entry_point == "sfjax.gym:GymEnv"
    assert sfjax.gym.gym_id("map1") == "sfjax/Map1-v0" and sfjax.gym.gym_id("map1_goal2") == "sfjax/Map1Goal2-v0"
    # gymnasium.make checks render_mode against the class's metadata, before building the env
    assert sfjax.gym.GymEnv.metadata["render_modes"] == sfjax.gym.GymVectorEnv.metadata["render_modes"] == ["rgb_array"]


def test_only_sfjax_gym_imports_gymnasium():
    """``import sfjax`` does not need gymnasium: no module of the package but sfjax/gym.py imports it."""
    root = pathlib.Path(sfjax.__file__).parent
    importing = {
        str(p.relative_to(root))
        for p in root.rglob("*.py")
        if re.search(r"^\s*(import|from)\s+gymnasium\b", p.read_text(), re.MULTILINE)
    }
    assert importing == {"gym.py"}
