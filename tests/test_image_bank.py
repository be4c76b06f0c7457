"""The image-bank env (sfjax/mazes/image_bank.py), the paper's real-robot protocol: recorded frames
equal the live env's at the recorded poses, lattice dynamics and rewards, next-step auto-reset
through wrappers.batched, no retracing, A* from every start of map6, config errors.
16x16 frames and 2 images per (cell, heading) keep CPU compiles short."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfjax
from sfjax.mazes import astar, env as env_lib, image_bank, rollout, wrappers

# One worker records the module's banks and compiles its env (--dist loadgroup): the tests share them.
pytestmark = pytest.mark.xdist_group("image_bank")

# map6 (row 0 at the top; cell (r, c) is at x = c + .5, y = 9 - r - .5):
#   #########
#   #...#d.G#     goal (1, 7)
#   #.#.#.#.#
#   #.#.....#
#   #.b...#.#     cube b (4, 2)
#   ##..#.#.#
#   #.a.....#
#   #...#c..#
#   #########
EAST, NORTH, WEST, SOUTH = 0, 1, 2, 3
M = 2
STEP_LIMIT = 40


def pose_of(r, c, h):
    return np.array([c + 0.5, 9 - r - 0.5, h * np.pi / 2], np.float32)


@pytest.fixture(scope="module")
def env():
    return sfjax.make_env("map6", obs="depth", depth_noise="kinect", image_size=16, image_bank=M, step_limit=STEP_LIMIT)


@pytest.fixture(scope="module")
def fns(env):
    return jax.jit(env.reset), jax.jit(env.step)


def run(fns, pose, actions, key=0):
    reset, step = fns
    s = reset(jax.random.PRNGKey(key), jnp.asarray(pose))
    out = [s]
    for a in actions:
        s = step(s, a)
        out.append(s)
    return out


def cell_of(env, state):
    return tuple(int(v) for v in env.bank.cell_rc[int(state.data.cell)]), int(state.data.heading)


# ---- the bank --------------------------------------------------------------------------------


def test_bank_shape_index_arrays_and_memory(env):
    bank = env.bank
    assert isinstance(env, image_bank.ImageBankEnv)
    assert bank.num_cells == int(env.layout.free.sum()) == 35  # every free cell of map6, goal included
    assert bank.frames.shape == (35, 4, M, 16, 16, 1) and bank.frames.dtype == jnp.float16
    assert bank.poses.shape == (35, 4, M, 3) and bank.nbytes == 35 * 4 * M * 16 * 16 * 2
    rc = bank.cell_rc
    assert np.array_equal(bank.rc_to_cell[rc[:, 0], rc[:, 1]], np.arange(35))
    assert (bank.rc_to_cell[env.layout.blocked] == -1).all()
    # recorded poses: around the lattice pose of their (cell, heading), by about the configured std
    d = np.asarray(bank.poses) - image_bank.lattice_poses(env.layout, rc)[:, :, None]
    assert np.all(np.abs(d) < 0.3) and 0.02 < d[..., :2].std() < 0.09 and 0.02 < d[..., 2].std() < 0.09


def test_env_interface_sizes(env):
    """The image-bank env has the live env's interface (``sfjax.mazes.base``), through wrappers too."""
    assert isinstance(env, sfjax.mazes.Env) and env.unwrapped is env
    assert env.observation_size == env.observation_shape == (16, 16, 4) and env.action_size == 4
    venv = wrappers.batched(env)
    assert venv.unwrapped is env and venv.observation_size == (16, 16, 4) and venv.action_size == 4
    assert venv.obs_dtype == env.obs_dtype == jnp.float32


def test_kinect_bank_frames_are_the_live_frames_at_the_recorded_poses(env):
    """Re-render with the live env and each frame's documented key: the same frame (the Kinect
    noise included), up to float16 storage."""
    bank, live = env.bank, env.live
    n = bank.num_cells * 4 * M
    keys = jax.random.split(jax.random.PRNGKey(env.config.bank_seed), n)
    k_frame = jax.vmap(lambda k: jax.random.split(k)[1])(keys)
    idx = np.array([0, 1, 7, 100, 181, n - 1])
    poses = np.asarray(bank.poses).reshape(n, 3)[idx]
    want = jax.jit(jax.vmap(lambda p, k: live.frame(live._place(p), k)))(jnp.asarray(poses), k_frame[idx])
    got = np.asarray(bank.frames).reshape(n, 16, 16, 1)[idx].astype(np.float32)
    want = np.asarray(want)
    close = np.isclose(got, want, rtol=2e-3, atol=1e-3)
    assert close.mean() > 0.99, close.mean()  # a quantisation step may flip at a rounding edge
    assert (got == 0).mean() == pytest.approx((want == 0).mean(), abs=0.01)  # no returns: the same


@pytest.fixture(scope="module")
def clean_live():
    return sfjax.make_env("map6", obs="depth", image_size=16)


def test_unperturbed_bank_equals_the_live_frame_at_the_lattice_pose(clean_live):
    bank = image_bank.record_bank(
        clean_live, images_per_pose=1, noise_xy=0.0, noise_yaw=0.0, dtype="float32", batch_size=64
    )
    lattice = image_bank.lattice_poses(clean_live.layout, bank.cell_rc)  # [35, 4, 3]
    np.testing.assert_array_equal(np.asarray(bank.poses)[:, :, 0], lattice)
    want = jax.jit(jax.vmap(lambda p: clean_live.frame(clean_live._place(p), jax.random.PRNGKey(0))))(
        jnp.asarray(lattice.reshape(-1, 3))
    )
    np.testing.assert_allclose(
        np.asarray(bank.frames)[:, :, 0].reshape(want.shape), np.asarray(want), rtol=1e-5, atol=1e-5
    )
    # ... and the eager, unbatched MazeEnv.frame of one lattice pose
    r, c = bank.cell_rc[5]
    one = clean_live.frame(clean_live._place(jnp.asarray(pose_of(r, c, WEST))), jax.random.PRNGKey(1))
    np.testing.assert_allclose(np.asarray(bank.frames[5, WEST, 0]), np.asarray(one), rtol=1e-5, atol=1e-5)


def test_bank_depends_on_the_seed_only(clean_live):
    a = image_bank.record_bank(clean_live, images_per_pose=1, seed=3, batch_size=9)  # 140 = 15 x 9 + 5
    b = image_bank.record_bank(clean_live, images_per_pose=1, seed=3, batch_size=1000)
    c = image_bank.record_bank(clean_live, images_per_pose=1, seed=4, batch_size=1000)
    # equal up to float rounding (vmaps of other sizes may fuse, e.g. into FMAs, differently)
    np.testing.assert_allclose(np.asarray(a.poses), np.asarray(b.poses), rtol=0, atol=1e-6)
    frames_a, frames_b = np.asarray(a.frames, np.float32), np.asarray(b.frames, np.float32)
    assert np.isclose(frames_a, frames_b, rtol=2e-3, atol=1e-3).mean() > 0.999
    assert not np.array_equal(np.asarray(a.poses), np.asarray(c.poses))


# ---- lattice dynamics and rewards ------------------------------------------------------------


def test_turns_forward_and_info_pose(env, fns):
    s = run(fns, pose_of(1, 1, EAST), [1, 2, 2, 1, 3, 3, 0])
    assert [cell_of(env, x) for x in s] == [
        ((1, 1), EAST),
        ((1, 1), NORTH),
        ((1, 1), EAST),
        ((1, 1), SOUTH),
        ((1, 1), EAST),
        ((1, 2), EAST),
        ((1, 3), EAST),
        ((1, 3), EAST),
    ]
    np.testing.assert_allclose(np.asarray(s[3].info["pose"]), pose_of(1, 1, SOUTH), atol=1e-6)
    np.testing.assert_allclose(np.asarray(s[6].info["pose"]), pose_of(1, 3, EAST), atol=1e-6)
    for x in s[1:]:
        assert float(x.reward) == pytest.approx(-0.04) and not bool(x.info["collided"]) and not bool(x.done)
    assert [int(x.info["steps"]) for x in s] == list(range(8))
    assert float(s[-1].metrics["episode_return"]) == pytest.approx(-0.04 * 7)


@pytest.mark.parametrize(
    "start, what",
    [
        ((1, 1, WEST), "outer wall"),
        ((1, 3, EAST), "inner wall"),
        ((4, 1, EAST), "cube b"),
        ((7, 3, SOUTH), "bottom wall"),
    ],
)
def test_forward_into_a_wall_or_object_collides_and_stays(env, fns, start, what):
    s0, s1, s2 = run(fns, pose_of(*start), [3, 0])
    assert bool(s1.info["collided"]) and float(s1.reward) == pytest.approx(-1.0), what
    assert cell_of(env, s1) == cell_of(env, s0) and not bool(s1.done)
    np.testing.assert_array_equal(np.asarray(s1.info["pose"]), np.asarray(s0.info["pose"]))
    assert not bool(s2.info["collided"]) and float(s2.reward) == pytest.approx(-0.04)


def test_goal_step_reward_terminal_and_obs_from_the_bank(env, fns):
    s0, s1 = run(fns, pose_of(2, 7, NORTH), [3])
    assert bool(s1.info["success"]) and bool(s1.done) and not bool(s1.info["truncated"])
    assert float(s1.reward) == pytest.approx(1.0) and cell_of(env, s1) == (env.layout.goal, NORTH)
    # the frame stack rolls, and the newest frame is one of the goal cell's recordings
    assert bool(jnp.all(s1.obs[..., :3] == s0.obs[..., 1:]))
    goal = int(env.bank.rc_to_cell[env.layout.goal])
    recorded = np.asarray(env.bank.frames[goal, NORTH]).astype(np.float32)  # [M, 16, 16, 1]
    assert any(np.array_equal(np.asarray(s1.obs[..., -1:]), f) for f in recorded)
    assert s1.obs.dtype == jnp.float32 and s1.obs.shape == env.observation_shape == (16, 16, 4)


def test_step_limit_truncates(env):
    s = jax.jit(env.reset)(jax.random.PRNGKey(0), jnp.asarray(pose_of(7, 1, EAST)))
    s, hist = jax.jit(lambda s: jax.lax.scan(lambda s, _: (env.step(s, 0),) * 2, s, None, STEP_LIMIT))(s)
    assert not bool(jnp.any(hist.done[:-1])) and bool(hist.done[-1]) and bool(hist.info["truncated"][-1])
    assert not bool(jnp.any(hist.info["success"]))
    assert float(s.metrics["episode_return"]) == pytest.approx(-0.04 * STEP_LIMIT, abs=1e-5)


def test_random_starts_are_mazeenv_starts(env):
    """The same rng gives the start (cell, heading) MazeEnv draws (without its jitter)."""
    keys = jax.random.split(jax.random.PRNGKey(5), 64)
    bank_pose = np.asarray(jax.vmap(env.sample_pose)(keys))
    live_pose = np.asarray(jax.vmap(env.live.sample_pose)(keys))
    lay = env.layout
    a, b = astar.pose_to_state(lay, bank_pose), astar.pose_to_state(lay, live_pose)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    rows, cols, _ = (np.asarray(x) for x in a)
    assert lay.starts[rows, cols].all() and len(set(zip(rows, cols))) > 10


def test_reset_at_a_blocked_pose_is_refused(env):
    with pytest.raises(ValueError, match=r"cell \(4, 2\), not a reachable free cell"):
        env.reset(jax.random.PRNGKey(0), pose_of(4, 2, EAST))


# ---- wrappers, retracing, A* -----------------------------------------------------------------


def test_auto_reset_on_the_next_step(env):
    venv = wrappers.batched(env)
    reset, step = jax.jit(venv.reset), jax.jit(venv.step)
    s = reset(jax.random.split(jax.random.PRNGKey(0), 2), jnp.stack([pose_of(2, 7, NORTH), pose_of(7, 1, EAST)]))
    s = step(s, jnp.array([3, 0]))
    assert bool(s.done[0]) and not bool(s.done[1]) and not bool(s.info["reset"][0])
    assert float(s.reward[0]) == pytest.approx(1.0) and int(s.metrics["episode_steps"][0]) == 1
    assert tuple(env.bank.cell_rc[int(s.data.cell[0])]) == env.layout.goal
    s = step(s, jnp.array([3, 0]))
    assert bool(s.info["reset"][0]) and not bool(s.done[0]) and float(s.reward[0]) == 0.0
    assert not bool(s.info["success"][0]) and not bool(s.info["collided"][0])
    assert int(s.info["steps"][0]) == 0 and int(s.info["steps"][1]) == 2 and not bool(s.info["reset"][1])
    frames = [s.obs[0][..., i : i + 1] for i in range(4)]
    assert all(bool(jnp.all(f == frames[0])) for f in frames)  # 4 copies of the first frame
    r, c = env.bank.cell_rc[int(s.data.cell[0])]
    assert env.layout.starts[r, c]
    np.testing.assert_allclose(np.asarray(s.info["pose"][0]), pose_of(r, c, int(s.data.heading[0])), atol=1e-6)
    s = step(s, jnp.array([0, 0]))
    assert int(s.metrics["episode_steps"][0]) == 1 and float(s.metrics["episode_return"][0]) == pytest.approx(-0.04)


def test_no_retracing(env):
    venv = wrappers.batched(env)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(s, a):
        return env.step(s, a)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def vstep(s, a):
        return venv.step(s, a)

    s = jax.jit(env.reset)(jax.random.PRNGKey(0))
    vs = jax.jit(venv.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    for a in (3, 1, 0, 2, 3):
        s = step(s, jnp.asarray(a))
        vs = vstep(vs, jnp.full((3,), a, jnp.int32))
    assert int(s.info["steps"]) == 5


def test_astar_reaches_the_goal_from_every_start_optimally(env):
    """Every start cell x 4 headings: A* (rollout.astar_policy, replanning from info['pose'])
    reaches the goal in exactly the optimal number of actions n, without collisions, and the
    episode returns 1 - 0.04 (n - 1)."""
    lay = env.layout
    starts = np.argwhere(lay.starts)
    states = np.array([(r, c, h) for r, c in starts for h in range(4)])
    poses = np.stack([pose_of(*s) for s in states])
    n_opt = astar.bfs_cost_to_go(lay)[states[:, 0], states[:, 1], states[:, 2]]
    venv = wrappers.batched(env, auto_reset=False)
    policy = rollout.astar_policy(env)
    n = len(states)

    @jax.jit
    def episodes(key):
        s = venv.reset(jax.random.split(key, n), jnp.asarray(poses))

        def body(carry, k):
            s, alive, ret, steps, coll = carry
            s2 = venv.step(s, jax.vmap(policy)(s, jax.random.split(k, n)))
            ret = ret + jnp.where(alive, s2.reward, 0.0)
            steps, coll = steps + alive, coll + (alive & s2.info["collided"])
            return (s2, alive & ~s2.done, ret, steps, coll), None

        init = (s, jnp.ones(n, bool), jnp.zeros(n), jnp.zeros(n, jnp.int32), jnp.zeros(n, jnp.int32))
        (s, alive, ret, steps, coll), _ = jax.lax.scan(body, init, jax.random.split(key, STEP_LIMIT))
        return s, alive, ret, steps, coll

    s, alive, ret, steps, coll = episodes(jax.random.PRNGKey(0))
    assert not bool(jnp.any(alive)) and bool(jnp.all(s.info["success"])) and int(jnp.sum(coll)) == 0
    np.testing.assert_array_equal(np.asarray(steps), n_opt)
    np.testing.assert_allclose(np.asarray(ret), astar.episode_reward(n_opt), atol=1e-5)


def test_rollout_evaluate_scores_the_paper_formula(env):
    stats = jax.jit(lambda k: rollout.evaluate(env, rollout.astar_policy(env), k, 50))(jax.random.PRNGKey(12345))
    assert bool(jnp.all(stats.success)) and int(jnp.sum(stats.collisions)) == 0
    np.testing.assert_allclose(stats.reward, 1 - 0.04 * (stats.steps - 1), atol=1e-5)


# ---- config ----------------------------------------------------------------------------------


def test_config_keys_and_defaults():
    keys = env_lib.config_keys()
    for k in ("image_bank", "bank_noise_xy", "bank_noise_yaw", "bank_seed", "bank_dtype"):
        assert k in keys
    cfg = env_lib.make_config(sfjax.load("map6"))
    assert cfg.image_bank == 0 and cfg.bank_noise_xy == 0.05 and cfg.bank_noise_yaw == 0.05
    assert cfg.bank_seed == 0 and cfg.bank_dtype == "float16"


@pytest.mark.parametrize(
    "overrides, says",
    [
        (dict(image_bank=-1), "image_bank must be >= 0"),
        (dict(image_bank=1.5), "image_bank must be an integer"),
        (dict(image_bank=True), "image_bank must be an integer"),
        (dict(image_bank=2, bank_noise_xy=-0.1), "bank_noise_xy must be a number >= 0"),
        (dict(image_bank=2, bank_noise_yaw="big"), "bank_noise_yaw must be a number >= 0"),
        (dict(image_bank=2, bank_seed="zero"), "bank_seed must be an integer"),
        (dict(image_bank=2, bank_dtype="int8"), "bank_dtype='int8' is not one of float16, float32"),
        (dict(image_banks=2), "unknown key 'image_banks'"),
    ],
)
def test_bad_config_is_refused_naming_the_key(overrides, says):
    with pytest.raises(ValueError, match=says.replace("(", r"\(").replace(")", r"\)")):
        sfjax.make_env("map6", obs="depth", **overrides)


def test_image_bank_env_needs_images():
    lay = sfjax.load("map6")
    with pytest.raises(ValueError, match="image_bank must be >= 1 for an ImageBankEnv"):
        image_bank.ImageBankEnv(lay, env_lib.make_config(lay, image_size=16))
    with pytest.raises(ValueError, match="images_per_pose must be >= 1"):
        image_bank.record_bank(None, images_per_pose=0)


def test_trainer_runs_on_the_bank_env(env):
    """The trainer (its SF-RL next-frame path, replay, periodic and final tests) on an ImageBankEnv."""
    from sfjax.agent import trainer
    from sfjax.agent.config import AgentConfig, NetworkConfig, RunConfig

    net = NetworkConfig(
        conv_features=(8, 8, 8),
        conv_kernels=(4, 3, 3),
        conv_strides=(2, 2, 1),
        feature_dim=16,
        decoder_features=(16, 8, 8),
        decoder_upsample="resize_conv",
        psi_hidden=16,
        dtype="float32",
    )
    agent = AgentConfig(
        kind="sf_rl",
        lr=1e-3,
        batch_size=8,
        target_update_every=3,
        update_every=4,
        learning_starts=8,
        replay_capacity=64,
        eps_decay_steps=100,
        max_tasks=2,
    )
    run_cfg = RunConfig(num_envs=4, chunk_steps=16, eval_steps=32, eval_envs=4, final_test_episodes=4)
    stage = trainer.make_stage(agent, net, run_cfg, env, 0)
    ts = stage.init(jax.random.PRNGKey(0))
    ts, m = stage.run_chunk(ts)
    assert stage.env_steps(ts) == 16 and int(np.asarray(m["chunk_updates"])) == 2
    # depth frames are kept as float16 (agent.replay_float_dtype), the env's float32 frames cast
    assert ts.replay.frames.dtype == jnp.float16 and ts.next_frames.frames.dtype == jnp.float16
    newest = np.asarray(ts.replay.frames[0, 3]).astype(np.float32)  # written by the 4th add
    assert newest.max() > 0.1  # real depth, not the zero init
    assert np.isfinite(float(m["sf_td"])) and np.isfinite(float(m["recon"]))
    row = stage.final_test(ts, 0)
    assert row["episodes"] == 4 and np.isfinite(row["reward_mean"])
