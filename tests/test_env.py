"""The env: reward and termination rules, contact-based collisions, auto-reset, determinism,
shapes, and no retracing. A tiny maze and 16x16 frames keep CPU compiles short."""

import functools

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sfjax
from sfjax.mazes import env as env_lib, layout, rollout, wrappers
from sfjax.mazes.world import WorldConfig

TINY = """#######
#..#.G#
#.a...#
#...#.#
#######"""
# cells: (r, c) -> world (c + .5, 5 - r - .5). Heading 0 east, 1 north.
EAST, NORTH, WEST, SOUTH = 0.0, np.pi / 2, np.pi, -np.pi / 2
# The tests of the compiled fns / venv_fns run on one xdist worker (--dist loadgroup): one compile each.
ENV_FNS = pytest.mark.xdist_group("env_fns")


@pytest.fixture(scope="module")
def env():
    lay = layout.parse(TINY, name="tiny")
    return env_lib.MazeEnv(lay, env_lib.make_config(lay, image_size=16, step_limit=30))


@pytest.fixture(scope="module")
def fns(env):
    return jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def venv_fns(env):
    """The batched env's reset and step, jitted once for the module's batched tests."""
    venv = wrappers.batched(env)
    return jax.jit(venv.reset), jax.jit(venv.step)


def run(fns, pose, actions, key=0):
    reset, step = fns
    s = reset(jax.random.PRNGKey(key), jnp.array(pose, jnp.float32))
    out = []
    for a in actions:
        s = step(s, a)
        out.append(s)
    return out


@ENV_FNS
def test_goal_step_reward_and_terminal(fns):
    # (2, 5) is just south of the goal (1, 5): face north, go.
    (s,) = run(fns, (5.5, 2.5, NORTH), [3])
    assert bool(s.info["success"]) and bool(s.done) and not bool(s.info["truncated"])
    assert float(s.reward) == pytest.approx(1.0)


@ENV_FNS
def test_collision_with_wall_costs_minus_one(fns):
    # (3, 3) facing east into the wall at (3, 4).
    s1, s2 = run(fns, (3.5, 1.5, EAST), [3, 0])
    assert bool(s1.info["collided"]) and float(s1.reward) == pytest.approx(-1.0)
    assert not bool(s1.done)
    # bumped, not through: the robot stays in its cell, and standing still afterwards is free
    assert np.floor(float(s1.info["pose"][0])) == 3
    assert not bool(s2.info["collided"]) and float(s2.reward) == pytest.approx(-0.04)


@ENV_FNS
def test_collision_with_object_and_turning_next_to_walls(fns):
    # (2, 1) facing east into cube 'a' at (2, 2); then turning on the spot next to walls is free.
    s = run(fns, (1.5, 2.5, EAST), [3, 1, 1, 1, 2])
    assert bool(s[0].info["collided"])
    assert not any(bool(x.info["collided"]) for x in s[1:])
    assert all(float(x.reward) == pytest.approx(-0.04) for x in s[1:])


def test_collision_is_read_from_contacts_not_the_grid():
    """Disable the cube's contacts in the MJX model: the grid still calls the cell blocked, but
    the robot now drives through it without a collision, so the flag comes from physics."""
    lay = layout.parse(TINY, name="tiny")
    env = env_lib.MazeEnv(lay, env_lib.make_config(lay, image_size=16))
    cube = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, "obj_a_0")
    env.mj_model.geom_contype[cube] = env.mj_model.geom_conaffinity[cube] = 0
    env.set_model(env.mj_model)
    (s,) = run((jax.jit(env.reset), jax.jit(env.step)), (1.5, 2.5, EAST), [3])
    assert not bool(s.info["collided"])
    assert np.floor(float(s.info["pose"][0])) == 2  # inside the cube's cell


def test_no_collision_episode_scores_paper_formula(env):
    stats = jax.jit(lambda k: rollout.evaluate(env, rollout.astar_policy(env), k, 8))(jax.random.PRNGKey(3))
    assert bool(jnp.all(stats.success)) and int(jnp.sum(stats.collisions)) == 0
    np.testing.assert_allclose(stats.reward, 1 - 0.04 * (stats.steps - 1), atol=1e-5)


@ENV_FNS
def test_step_limit_truncates(fns):
    s = run(fns, (1.5, 1.5, EAST), [0] * 30)
    assert not any(bool(x.done) for x in s[:-1])
    assert bool(s[-1].done) and bool(s[-1].info["truncated"]) and not bool(s[-1].info["success"])
    assert float(s[-1].metrics["episode_return"]) == pytest.approx(-0.04 * 30, abs=1e-5)


@ENV_FNS
def test_auto_reset_on_the_next_step(env, venv_fns):
    reset, step = venv_fns
    s = reset(jax.random.split(jax.random.PRNGKey(0), 2), jnp.array([[5.5, 2.5, NORTH], [1.5, 1.5, EAST]]))
    s = step(s, jnp.array([3, 0]))
    # the done step shows the terminal observation: the robot is in the goal cell
    assert bool(s.done[0]) and not bool(s.done[1]) and not bool(s.info["reset"][0])
    assert float(s.reward[0]) == pytest.approx(1.0) and int(s.metrics["episode_steps"][0]) == 1
    r, col = env.layout.world_to_cell(*np.asarray(s.info["pose"][0][:2]))
    assert (int(np.floor(r)), int(np.floor(col))) == env.layout.goal
    s = step(s, jnp.array([3, 0]))
    # the next step starts the new episode: reward 0, not done, reset flagged, steps 0
    assert bool(s.info["reset"][0]) and not bool(s.done[0]) and float(s.reward[0]) == 0.0
    assert int(s.info["steps"][0]) == 0 and int(s.info["steps"][1]) == 2 and not bool(s.info["reset"][1])
    c = env.channels
    frames = [s.obs[0][..., i * c : (i + 1) * c] for i in range(4)]
    assert all(bool(jnp.all(f == frames[0])) for f in frames)  # 4 copies of the first frame
    r, col = env.layout.world_to_cell(*np.asarray(s.info["pose"][0][:2]))
    assert env.layout.starts[int(np.floor(r)), int(np.floor(col))]
    s = step(s, jnp.array([0, 0]))
    assert int(s.metrics["episode_steps"][0]) == 1 and float(s.metrics["episode_return"][0]) == pytest.approx(-0.04)


@ENV_FNS
def test_frame_stack_rolls(fns):
    s0 = fns[0](jax.random.PRNGKey(0), jnp.array([1.5, 1.5, EAST]))
    s1 = fns[1](s0, 1)
    assert bool(jnp.all(s1.obs[..., :3] == s0.obs[..., 1:]))
    assert not bool(jnp.all(s1.obs[..., 3] == s0.obs[..., 3]))  # turned: a new view


@ENV_FNS
def test_determinism_per_seed(venv_fns):
    """Two envs from random starts (the seed draws the starts and the control noise): the same
    seed gives the same frames and poses, another seed other poses. The module's compiled batched
    reset and step serve every episode."""
    reset, step = venv_fns

    def episode(seed):
        s = reset(jax.random.split(jax.random.PRNGKey(seed), 2))
        for a in ([3, 1], [3, 3], [2, 0]):
            s = step(s, jnp.array(a))
        return jax.device_get(s)

    a, b, c = episode(7), episode(7), episode(8)
    chex.assert_trees_all_equal(a.obs, b.obs)
    chex.assert_trees_all_equal(a.info["pose"], b.info["pose"])
    assert not np.array_equal(np.asarray(a.info["pose"]), np.asarray(c.info["pose"]))


def test_no_retracing(env):
    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(s, a):
        return env.step(s, a)

    s = jax.jit(env.reset)(jax.random.PRNGKey(0))
    for a in (3, 1, 0, 2, 3):
        s = step(s, jnp.asarray(a))
    assert int(s.info["steps"]) == 5


@pytest.mark.parametrize(
    "overrides, shape, dtype",
    [
        (dict(obs="gray"), (16, 16, 4), jnp.uint8),
        (dict(obs="rgb"), (16, 16, 12), jnp.uint8),
        (dict(obs="depth"), (16, 16, 4), jnp.float32),
        (dict(obs="depth", depth_noise="kinect"), (16, 16, 4), jnp.float32),
        (dict(obs="gray", frame_stack=2), (16, 16, 2), jnp.uint8),
    ],
)
def test_observation_kinds(overrides, shape, dtype):
    env = sfjax.make_env(layout.parse(TINY, name="tiny"), image_size=16, **overrides)
    s = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert s.obs.shape == shape == env.observation_shape and s.obs.dtype == dtype == env.obs_dtype
    assert not bool(jnp.any(jnp.isnan(s.obs.astype(jnp.float32))))
    rgb, depth = env.render(s)
    assert rgb.shape == (16, 16, 3) and rgb.dtype == jnp.uint8 and depth.shape == (16, 16)


def test_make_env_errors_name_the_key_and_choices():
    with pytest.raises(ValueError, match="unknown key 'wall_heigth'.*wall_height"):
        sfjax.make_env("map1", wall_heigth=2.0)
    with pytest.raises(ValueError, match="obs='ir' is not one of gray, rgb, depth"):
        sfjax.make_env("map1", obs="ir")
    with pytest.raises(ValueError, match="depth_noise='kinect' needs obs='depth'"):
        sfjax.make_env("map1", depth_noise="kinect")
    with pytest.raises(layout.LayoutError, match="unknown layout"):
        sfjax.make_env("map99")


def test_layout_header_sets_step_limit_and_override_wins():
    assert sfjax.make_env("map1").step_limit == 200
    assert sfjax.make_env("map3").step_limit == 500
    assert sfjax.make_env("map3", step_limit=7).step_limit == 7
    env = sfjax.make_env("map1", wall_height=2.0, substeps=5)
    assert env.config.world.wall_height == 2.0 and env.config.robot.substeps == 5


@functools.lru_cache
def _random_walk(**overrides):
    """(poses, collided, rewards) of 8 envs on Map1 for 40 random actions from one key (the
    defaults' walk, which both tests below compare against, is computed once a process)."""
    venv = wrappers.batched(sfjax.make_env("map1", image_size=8, **overrides))

    @jax.jit
    def roll(key):
        s = venv.reset(jax.random.split(key, 8))

        def body(s, k):
            s = venv.step(s, jax.random.randint(k, (8,), 0, 4))
            return s, (s.info["pose"], s.info["collided"], s.reward)

        return jax.lax.scan(body, s, jax.random.split(key, 40))[1]

    return jax.device_get(roll(jax.random.PRNGKey(3)))


def _same_dynamics(a, b, pose_atol):
    assert b[1].sum() > 5  # the random walk does bump into walls
    np.testing.assert_allclose(a[0], b[0], atol=pose_atol)
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_allclose(a[2], b[2], atol=1e-6)


@pytest.mark.slow  # 1,000-step random walks under a cheaper MJX setting
@pytest.mark.xdist_group("env_random_walk")  # one worker computes the default walk once
def test_four_line_search_steps_keep_the_dynamics():
    """The default line search (4 steps, env.EnvConfig.solver_ls_iterations) moves the robot as
    8 steps do: same poses, collisions and rewards on a random walk that bumps into walls."""
    assert env_lib.EnvConfig().solver_ls_iterations == 4
    _same_dynamics(_random_walk(), _random_walk(solver_ls_iterations=8), pose_atol=1e-5)


@pytest.mark.slow  # 1,000-step random walks under a cheaper MJX setting
@pytest.mark.xdist_group("env_random_walk")  # one worker computes the default walk once
def test_max_contacts_keeps_the_dynamics():
    """Solving only the nearest contacts (world.max_contacts, MJX's max_contact_points) changes
    nothing: same poses, collisions and rewards as solving every robot-box pair."""
    assert WorldConfig().max_contacts == 4  # the default: the walk of the test above
    _same_dynamics(_random_walk(), _random_walk(max_contacts=0), pose_atol=1e-4)


# ---- bad input: refused with one line before any compile (sfjax.mazes.checks) ----------------

ACTIONS_VALID = "valid: integers 0-3"


@pytest.mark.parametrize(
    "action, says",
    [
        (7, "action: 7 is out of range"),
        (-1, "action: -1 is out of range"),
        (4, "action: 4 is out of range"),
        (100, "action: 100 is out of range"),
        (2**31 - 1, "action: 2147483647 is out of range"),
        (2.7, "action: 2.7 (float64) is not an integer"),
        (True, "action: True (bool) is not an integer"),
        (np.array([3, 0, 5]), "action[2]: 5 is out of range"),
    ],
)
def test_bad_action_is_refused_before_tracing(env, action, says):
    """The check comes first in ``move``: no state is read, nothing is traced."""
    for step in (env.step, wrappers.batched(env).step):
        with pytest.raises(ValueError) as e:
            step(None, action)
        assert says in str(e.value) and ACTIONS_VALID in str(e.value) and "\n" not in str(e.value)


def test_traced_action_outside_0_to_3_stands_still():
    from sfjax.mazes import checks

    got = jax.jit(checks.action_index)(jnp.array([-1, 0, 1, 2, 3, 4, 7, 2**31 - 1]))
    np.testing.assert_array_equal(np.asarray(got), [0, 0, 1, 2, 3, 0, 0, 0])
    with pytest.raises(ValueError, match="action: dtype float32 is not an integer dtype"):
        jax.jit(checks.action_index)(jnp.float32(2.7))


@ENV_FNS
def test_traced_invalid_action_in_the_env_is_stand_still(fns):
    reset, step = fns
    s0 = reset(jax.random.PRNGKey(0), jnp.array([1.5, 1.5, EAST]))
    stand, bad = step(s0, 0), step(s0, 7)  # inside jit the 7 is traced: no check by value
    chex.assert_trees_all_equal(bad.info["pose"], stand.info["pose"])
    chex.assert_trees_all_equal(bad.obs, stand.obs)


@pytest.mark.parametrize(
    "pose, says",
    [
        ((np.nan, 2.5, 0.0), "pose: (nan, 2.5, 0) is not finite"),
        ((1.5, 2.5, np.inf), "pose: (1.5, 2.5, inf) is not finite"),
        ((1, 2), "pose: shape (2,) is not (3,)"),
        ((100.0, 2.5, 0.0), "pose: (100, 2.5, 0) is outside the 7 x 5 m map"),
        ((-0.5, 2.5, 0.0), "is outside the 7 x 5 m map"),
        ((0.5, 0.5, 0.0), "pose: (0.5, 0.5, 0) is in cell (4, 0), not a reachable free cell but a wall"),
        ((2.5, 2.5, 0.0), "is in cell (2, 2), not a reachable free cell but a wall or object"),  # cube 'a'
        (("x", 1, 2), "pose: dtype <U"),
    ],
)
def test_bad_pose_is_refused_before_tracing(env, pose, says):
    with pytest.raises(ValueError) as e:
        env.reset(jax.random.PRNGKey(0), pose=pose)
    msg = str(e.value)
    assert says in msg and "valid: 3 finite numbers (x, y, yaw) with 0 <= x < 7, 0 < y <= 5" in msg, msg
    with pytest.raises(ValueError, match=r"pose\[1\]: .* is not finite"):
        wrappers.batched(env).reset(jax.random.split(jax.random.PRNGKey(0), 2), [[1.5, 1.5, 0], [np.nan, 0, 0]])


@pytest.mark.parametrize(
    "overrides, says",
    [
        (dict(image_size="abc"), "image_size: 'abc' is not an integer (valid: an integer >= 1)"),
        (dict(image_size=0), "image_size: 0 is out of range (valid: an integer >= 1)"),
        (dict(step_limit=2.5), "step_limit: 2.5 is not an integer (valid: an integer >= 1)"),
        (dict(frame_stack=True), "frame_stack: True is not an integer"),
        (dict(goal_radius=0), "goal_radius: 0 is out of range (valid: a finite number > 0)"),
        (dict(goal_radius=-1.0), "goal_radius: -1.0 is out of range"),
        (dict(wall_height=-3), "wall_height: -3 is out of range (valid: a finite number > 0)"),
        (dict(wall_height=float("nan")), "wall_height: nan is not finite"),
        (dict(object_size=1.5), "object_size: 1.5 is out of range (valid: a finite number in (0, 1])"),
        (dict(substeps=0), "substeps: 0 is out of range (valid: an integer >= 1)"),
        (dict(timestep=0.0), "timestep: 0.0 is out of range"),
    ],
)
def test_bad_config_values_are_refused_naming_key_and_range(overrides, says):
    lay = layout.parse(TINY, name="tiny")  # make_config only: no world is built
    with pytest.raises(ValueError) as e:
        env_lib.make_config(lay, **overrides)
    assert str(e.value).startswith("env config: ") and says in str(e.value), str(e.value)


def test_env_interface_sizes_through_wrappers(env):
    """The Brax / Playground interface (``sfjax.mazes.base``): sizes on the env and through every
    wrapper, ``unwrapped`` the innermost env; the older names stay the same numbers."""
    assert isinstance(env, sfjax.mazes.Env)
    assert env.observation_size == env.observation_shape == (16, 16, 4) and env.action_size == env.num_actions == 4
    assert env.unwrapped is env
    for w in (wrappers.AutoReset(env), wrappers.batched(env), wrappers.batched(env, auto_reset=False)):
        assert isinstance(w, sfjax.mazes.Wrapper) and w.unwrapped is env and w.base is env
        assert (w.observation_size, w.action_size, w.num_actions) == ((16, 16, 4), 4, 4)
        assert (w.obs_dtype, w.step_limit, w.layout) == (jnp.uint8, 30, env.layout)
