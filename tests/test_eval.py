"""``sfjax.eval`` (the 50-start test of a policy export on any map, its video and trajectory plot),
the stage-end media of a training run (``log.media``) with TensorBoard and offline W&B logging.

One module run trains nothing: ``RandomStage`` keeps the trainer contract with a DQN network's
parameters drawn by numpy (no init compile) and fake chunks, so ``sfjax.train`` writes a real
policy export at the stage end and makes its media from it, on a tiny maze at 16x16 frames. The
network's test program is compiled once there and reused by the API and CLI tests (the same env and
shapes); the A* test compiles the planner's once.
"""

from __future__ import annotations

import glob
import json
import os
import re
import struct

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct as flax_struct

import sfjax
from sfjax import eval as eval_lib, media, train
from sfjax.cli import compose as cli, loop as cli_loop
from sfjax.mazes import astar, layout as layout_lib

pytestmark = pytest.mark.xdist_group("eval_tiny_run")  # one worker: one compile of each test program

TINY = """;@ name: tiny
;@ step_limit: 30
#######
#..#.G#
#.a...#
#...#.#
#######
"""
EPISODES = 50
OVERRIDES = [
    "agent=dqn",
    "preset=cpu",
    "env.image_size=16",
    "run.num_seeds=2",
    "run.num_envs=2",
    "run.chunk_steps=20",
    "run.steps_per_stage=40",
    "run.eval_every=40",
    f"run.final_test_episodes={EPISODES}",
    "log.progress=false",
    "log.media=video",
]
try:
    import wandb  # noqa: F401  (the `wandb` extra)

    OVERRIDES += ["log.wandb=true", "log.wandb_mode=offline"]
    HAVE_WANDB = True
except ImportError:
    HAVE_WANDB = False


@flax_struct.dataclass
class TS:
    params: dict
    memory: None
    hp: dict
    steps: jax.Array


class RandomStage:
    """A stage whose network is the real one with numpy-drawn parameters (one set per seed);
    chunks only count steps, tests return fixed numbers."""

    def __init__(self, agent, net, run, env, k, old_envs):
        from sfjax.agent import trainer

        self.run = run
        model = trainer.build_model(agent, net, env)
        obs = jnp.zeros((1,) + tuple(env.observation_shape), env.obs_dtype)
        learner = trainer.make_learner(agent, model, k, obs)
        self.abstract = jax.eval_shape(learner.init_params, jax.random.PRNGKey(0), obs)

    def init(self, rng, prev):
        def draw(s):
            gen = np.random.default_rng(s)
            return jax.tree_util.tree_map(lambda x: (0.3 * gen.standard_normal(x.shape)).astype(x.dtype), self.abstract)

        S = self.run.num_seeds
        params = jax.tree_util.tree_map(lambda *x: np.stack(x), *[draw(s) for s in range(S)])
        return TS(params=params, memory=None, hp={"eps_eval": np.zeros(S, np.float32)}, steps=jnp.zeros((), jnp.int32))

    def run_chunk(self, ts):
        return ts.replace(steps=ts.steps + self.run.chunk_steps), {"loss": 1.0, "updates": 0}

    def evaluate(self, ts, rng, task):
        S = self.run.num_seeds
        return {"reward_mean": np.full(S, -1.0), "reward_std": np.zeros(S), "episodes": np.full(S, 4)}

    def final_test(self, ts, task):
        one = dict(successes=0, episodes=1, reward_mean=-1.0, reward_std=0.0, steps_mean=1.0, steps_std=0.0)
        return [dict(one) for _ in range(self.run.num_seeds)]

    def env_steps(self, ts):
        return int(ts.steps)


def _stub_astar(env, test_seed, episodes):
    return dict(successes=episodes, episodes=episodes, reward_mean=0.8, reward_std=0.1, steps_mean=6.0, steps_std=2.0)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval_run")
    lay = root / "tiny.txt"
    lay.write_text(TINY)
    run_dir = root / "run"
    mp = pytest.MonkeyPatch()
    mp.setattr(cli_loop, "astar_test", _stub_astar)
    mp.setenv("WANDB_MODE", "offline")
    mp.setenv("WANDB_SILENT", "true")
    try:
        cfg = cli.compose(OVERRIDES + ["task=map1", f"task.stages=['{lay}']", "task.name=tiny"])
        train.run(cfg, make_stage=RandomStage, run_dir=run_dir)
    finally:
        mp.undo()
    return run_dir, str(lay)


def _read_video(path):
    import imageio.v2 as iio

    return np.stack(iio.mimread(path, memtest=False))


def _check_episodes(data, layout):
    """eval.json's episodes agree with its summary and with the env's reward rule."""
    r = data["rewards"]
    for s in data["seeds"]:
        eps, m = s["episodes"], s["summary"]
        assert len(eps) == data["episodes"] == m["episodes"] == EPISODES
        assert m["successes"] == sum(e["success"] for e in eps)
        assert m["reward_mean"] == pytest.approx(np.mean([e["return"] for e in eps]), abs=1e-5)
        assert m["steps_mean"] == pytest.approx(np.mean([e["steps"] for e in eps]))
        for e in eps:
            # a step earns step_reward, the goal step goal_reward instead, a collision collision_reward more
            want = e["success"] * r["goal"] + (e["steps"] - e["success"]) * r["step"] + e["collisions"] * r["collision"]
            assert e["return"] == pytest.approx(want, abs=1e-4)
            assert 1 <= e["steps"] <= data["step_limit"]
            assert e["success"] or e["steps"] == data["step_limit"]
            row, col = (int(np.floor(v)) for v in layout.world_to_cell(*e["start"][:2]))
            assert layout.free[row, col] and (row, col) != tuple(layout.goal)
    starts = {tuple(np.round(e["start"], 4)) for e in data["seeds"][0]["episodes"]}
    assert len(starts) == EPISODES  # 50 distinct random starts


def _tb_tags(run_dir):
    """{tag: kinds} of the run's TensorBoard events (TFRecord frames of Event protos)."""
    from tensorboardX.proto import event_pb2

    tags = {}
    for path in glob.glob(os.path.join(run_dir, "tb", "events.*")):
        data = open(path, "rb").read()
        i = 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i : i + 8])
            ev = event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
            i += 12 + n + 4
            for v in ev.summary.value:
                tags.setdefault(v.tag, set()).add(v.WhichOneof("value"))
    return tags


def test_stage_end_media_and_tensorboard(tiny_run):
    run_dir, lay_path = tiny_run
    lay = layout_lib.load(lay_path)
    out = run_dir / "media" / "stage0_tiny"
    data = json.loads((out / "eval.json").read_text())
    assert data["policy"]["stage"] == 0 and data["test_map"] == "tiny" and data["test_seed"] == 12345
    assert [s["seed"] for s in data["seeds"]] == [0, 1]
    _check_episodes(data, lay)
    # the video: episode 0 of seed 0, a frame per pose (start + each step), camera | map
    frames = _read_video(data["media"]["video"])
    steps = data["seeds"][0]["episodes"][0]["steps"]
    assert data["media"]["video"].endswith("rollout_seed0_ep0.mp4")
    # 16 x 16 px upscaled 16x | 8 px | 7 cells x 51 px (256 // 5 rows), rounded up to 624
    assert frames.shape[0] == steps + 1 and frames.shape[1:] == (media.FRAME_HEIGHT, 624, 3)
    assert frames[:, :, :256].std() > 5 and frames[:, :, 264:].std() > 5  # both halves show something
    # the trajectory plots, one per seed, of the documented size
    import imageio.v3 as iio

    for seed in (0, 1):
        png = iio.imread(out / f"trajectories_seed{seed}.png")
        assert png.shape[:2] == media.plot_size(lay)
    # TensorBoard: the scalars, the plot as an image, the video as an animated image and its path
    tags = _tb_tags(str(run_dir))
    assert tags["media/stage0_tiny/trajectories"] == {"image"} and tags["media/stage0_tiny/rollout"] == {"image"}
    assert tags["media/stage0_tiny/video_path/text_summary"] == {"tensor"}
    assert tags["train/loss"] == {"simple_value"}


@pytest.mark.skipif(not HAVE_WANDB, reason="the wandb extra is not installed")
def test_offline_wandb_run_has_the_scalars_and_the_media(tiny_run):
    """log.wandb=true with WANDB_MODE=offline: the run's W&B files hold the scalars and the media."""
    run_dir, _ = tiny_run
    run_id = (run_dir / "wandb_id.txt").read_text().strip()
    (offline,) = glob.glob(str(run_dir / "wandb" / f"offline-run-*-{run_id}"))
    assert os.path.getsize(os.path.join(offline, f"run-{run_id}.wandb")) > 1000
    records = open(os.path.join(offline, f"run-{run_id}.wandb"), "rb").read()  # history rows hold their keys
    for key in (b"train/loss", b"eval/tiny/reward_mean", b"test/tiny/successes", b"media/stage0_tiny/trajectories"):
        assert key in records, key
    assert glob.glob(os.path.join(offline, "files", "media", "images", "media", "stage0_tiny", "trajectories_*.png"))
    assert glob.glob(os.path.join(offline, "files", "media", "videos", "media", "stage0_tiny", "rollout_*.mp4"))


def test_evaluate_api_and_cli_give_the_stage_end_numbers(tiny_run, tmp_path, capsys):
    run_dir, lay_path = tiny_run
    lay = layout_lib.load(lay_path)
    stage_end = json.loads((run_dir / "media" / "stage0_tiny" / "eval.json").read_text())
    res = sfjax.evaluate(run_dir, seed=1, video="none", plot=False, write=False)
    assert res.seeds == [1] and res.data["seeds"][0] == stage_end["seeds"][1]  # the same starts and actions
    # the CLI: a table, eval.json and the media in the default output dir
    assert eval_lib.main([str(run_dir), "--video", "gif", "--layout", lay_path]) == 0
    printed = capsys.readouterr().out
    out = run_dir / "eval" / "stage0_tiny_on_tiny"
    assert f"{out / 'eval.json'}" in printed and "   all " in printed
    data = json.loads((out / "eval.json").read_text())
    assert data["command"].startswith("python -m sfjax.eval ") and data["seeds"] == stage_end["seeds"]
    _check_episodes(data, lay)
    for s in data["seeds"]:
        m = s["summary"]
        assert f"{m['successes']:>4d}/{m['episodes']:<4d}" in printed
    frames = _read_video(out / "rollout_seed0_ep0.gif")
    assert frames.shape[0] == data["seeds"][0]["episodes"][0]["steps"] + 1
    # ε = 1 acts at random: other actions than the greedy test's
    rnd = sfjax.evaluate(run_dir, seed=0, epsilon=1.0, video="none", out_dir=tmp_path / "eps")
    assert rnd.data["policy"]["epsilon"] == 1.0 and os.path.exists(tmp_path / "eps" / "eval.json")
    assert [e["steps"] for e in rnd.data["seeds"][0]["episodes"]] != [
        e["steps"] for e in stage_end["seeds"][0]["episodes"]
    ]


@pytest.mark.slow  # the planner's own program; the default run checks eval.json on the network's
def test_astar_reaches_the_goal_from_every_start_in_the_optimal_steps(tiny_run, tmp_path):
    _, lay_path = tiny_run
    lay = layout_lib.load(lay_path)
    res = sfjax.evaluate("astar", layout=lay_path, out_dir=tmp_path, video="mp4")
    data = json.loads((tmp_path / "eval.json").read_text())
    assert data["seeds"][0]["seed"] == "astar" and data["seeds"][0]["summary"]["successes"] == EPISODES
    _check_episodes(data, lay)
    for e in data["seeds"][0]["episodes"]:
        x, y, yaw = e["start"]
        row, col = (int(np.floor(v)) for v in lay.world_to_cell(x, y))
        h = int(np.round(yaw / (np.pi / 2))) % 4
        assert e["steps"] == len(astar.plan(lay, (row, col, h))) and e["collisions"] == 0
    frames = _read_video(tmp_path / "rollout_seedastar_ep0.mp4")
    assert frames.shape[0] == data["seeds"][0]["episodes"][0]["steps"] + 1 == len(res.frames)
    import imageio.v3 as iio

    assert iio.imread(tmp_path / "trajectories_seedastar.png").shape[:2] == media.plot_size(lay)


def test_bad_input_is_refused_in_one_line_before_any_compile(tiny_run, tmp_path, capsys):
    run_dir, lay_path = tiny_run
    cases = [
        ([str(tmp_path / "nope")], "nope: no such run directory"),
        ([str(run_dir), "--map", "map9"], "unknown map 'map9'"),
        ([str(run_dir), "--stage", "3"], "stage3: missing (exported stages: [0])"),
        ([str(run_dir), "--seed", "2"], "seed index 2 out of range (the run has seeds 0..1)"),
        ([str(run_dir), "--task", "map5"], "no learned task on map 'map5' (tasks: 0 tiny)"),
        ([str(run_dir), "--layout", str(tmp_path / "x.txt")], "x.txt: no such layout file"),
        (["astar"], "the A* test needs a map"),
        ([str(run_dir), "--video-episode", "50"], "video episode 50 out of range"),
        ([str(run_dir), "--episodes", "0"], "episodes must be >= 1, got 0"),
    ]
    for argv, says in cases:
        assert eval_lib.main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("sfjax.eval: error: ") and says in err[0], (argv, err)
    for bad, says in (
        ("log.media=movie", "log.media='movie': expected one of off, plot, video"),
        ("log.wandb_mode=cloud", "log.wandb_mode='cloud': expected one of online, offline, disabled"),
    ):
        with pytest.raises(cli.ConfigError, match=re.escape(says)):
            cli.build(cli.compose(["task=map1", bad]))
    # another map of the paper takes the run's env overrides (the network's input)
    source, overrides = eval_lib.test_env_spec(sfjax.load_policy(run_dir), map="map2")
    assert source == "map2" and overrides["image_size"] == 16


def test_video_frames_and_plot_from_poses():
    lay = layout_lib.parse(TINY, name="tiny")
    T = 6
    pose = np.array([[1.5 + 0.5 * t, 2.5, 0.0] for t in range(T + 1)], np.float32)
    obs = np.random.default_rng(0).integers(0, 255, (T + 1, 16, 16, 4), dtype=np.uint8)
    frames = media.video_frames(lay, pose, obs, steps=4, channels=1)
    assert frames.shape == (5, 256, 624, 3) and frames.dtype == np.uint8
    # the camera half is the newest frame, 16x upscaled (nearest)
    np.testing.assert_array_equal(frames[3, :256:16, :256:16, 0], obs[3, :, :, 3])
    # the trail grows: more trail-coloured pixels every frame
    trail = [(f == media.TRAIL_COLOR).all(-1).sum() for f in frames]
    assert all(b > a for a, b in zip(trail[1:], trail[2:])) and trail[0] == 0


def test_cli_prints_no_runtime_warning():
    """`python -m sfjax.eval` runs a module that `import sfjax` must not have imported already."""
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "sfjax.eval", "--help"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "usage: python -m sfjax.eval" in p.stdout, p.stderr
    assert "Warning" not in p.stderr, p.stderr


@pytest.mark.slow  # a real training run (minutes on a CPU)
def test_eval_gives_the_final_test_rows_of_a_real_run(tmp_path):
    """On the stage's own map, with the defaults, sfjax.eval runs the trainer's final test again:
    the same starts and greedy actions, so the same numbers, for every vmapped seed."""
    from sfjax import runlog

    from test_pose import TINY as REAL_TINY  # the tiny real run of the other CLI tests

    keep = [o for o in REAL_TINY if not o.startswith("run.final_test_episodes=")]
    overrides = keep + ["run.num_seeds=2", "agent.update_every=4", "log.media=plot"]
    train.run(cli.compose(overrides), run_dir=tmp_path)
    finals = [r for r in runlog.read_rows(tmp_path / "metrics.jsonl") if r["event"] == "final_test"]
    res = sfjax.evaluate(tmp_path, video="none", plot=False, write=False)
    stage_end = json.loads((tmp_path / "media" / "stage0_map1" / "eval.json").read_text())
    assert [r["seed"] for r in finals] == res.seeds == [0, 1]
    for row, got, media_seed in zip(finals, res.data["seeds"], stage_end["seeds"]):
        assert got["summary"]["episodes"] == EPISODES and got == media_seed
        for key in ("successes", "episodes", "reward_mean", "reward_std", "steps_mean", "steps_std", "collisions_mean"):
            assert got["summary"][key] == pytest.approx(row[key], abs=1e-5), key
