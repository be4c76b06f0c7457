"""The pose-regression analysis (sfjax/analysis/pose.py, the paper's Fig. 7).

The MLP and the error measures on a known function; the φ module it reads against the networks'
own; and the whole command on a tiny run directory built the way ``sfjax.train`` builds one
(config.yaml, then orbax checkpoints of ``Stage.init``'s TrainState through
``sfjax.checkpoints.Checkpoints``, the loop's meta). A real ``python -m sfjax.train task=tiny
preset=cpu`` run takes far longer than this file is allowed (14 minutes on the 2-core CPU).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from omegaconf import OmegaConf

from sfjax.analysis import pose as P
from sfjax.cli import compose as cli, loop as cli_loop

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A tiny real config (the one of test_cli's real-trainer test): map1, 16x16 gray frames, 20-step episodes.
TINY = [
    "task=map1",
    "agent=sf_rl",
    "preset=cpu",
    "env.image_size=16",
    "env.step_limit=20",
    "run.num_envs=2",
    "run.chunk_steps=20",
    "run.steps_per_stage=60",
    "run.eval_every=60",
    "run.eval_steps=20",
    "run.eval_envs=2",
    "run.final_test_episodes=3",
    "agent.learning_starts=20",
    "agent.batch_size=8",
    "agent.replay_capacity=64",
    "log.progress=false",
]


# ---- the regressor ----------------------------------------------------------------------------


def _synthetic(episodes=80, per=12, dim=48, noise=0.01, seed=0):
    """Poses uniform on an 8 x 8 m square with any heading; features a fixed random linear
    embedding of (x, y, cos, sin) plus noise."""
    rng = np.random.default_rng(seed)
    n = episodes * per
    pose = np.stack([rng.uniform(0.5, 7.5, n), rng.uniform(0.5, 7.5, n), rng.uniform(-np.pi, np.pi, n)], -1)
    emb = rng.normal(size=(4, dim))
    feats = P.pose_targets(pose) @ emb + noise * rng.normal(size=(n, dim))
    return feats.astype(np.float32), pose, np.repeat(np.arange(episodes), per)


def test_mlp_recovers_a_known_function():
    feats, pose, ep = _synthetic()
    ep_tr, ep_te = P.split_episodes(80, 0.2, seed=3)
    tr, te = np.nonzero(np.isin(ep, ep_tr))[0], np.nonzero(np.isin(ep, ep_te))[0]
    r = P.regress(feats, pose, tr, te, P.MLPConfig(steps=1500))
    h = r["heldout"]
    assert h["samples"] == len(te) == 16 * 12
    assert h["position_rmse_m"] < 0.25 and h["position_median_m"] < 0.15, h
    assert h["heading_median_deg"] < 5.0, h
    mean = P.errors(P.mean_pose_prediction(pose[tr], len(te)), pose[te])
    assert mean["position_rmse_m"] > 2.0 and mean["heading_median_deg"] > 45.0, mean
    assert mean["position_rmse_m"] > 8 * h["position_rmse_m"]
    # a constant feature (std 0) must not break the standardisation
    feats2 = np.concatenate([feats, np.full((len(feats), 1), 3.0, np.float32)], 1)
    h2 = P.regress(feats2, pose, tr, te, P.MLPConfig(steps=300))["heldout"]
    assert all(math.isfinite(v) for v in h2.values())


def test_errors_and_split():
    pose = np.array([[1.0, 2.0, math.radians(179.0)], [0.0, 0.0, 0.0]])
    pred = P.pose_targets(np.array([[1.0, 2.0, math.radians(-179.0)], [3.0, 4.0, math.pi / 2]]))
    e = P.errors(pred, pose)
    assert e["position_median_m"] == pytest.approx(2.5) and e["position_rmse_m"] == pytest.approx(math.sqrt(12.5))
    assert e["heading_mean_deg"] == pytest.approx((2.0 + 90.0) / 2, abs=1e-4)  # across the ±180 wrap: 2, not 358
    tr, te = P.split_episodes(10, 0.2, seed=1)
    assert len(te) == 2 and len(tr) == 8 and not set(tr) & set(te) and set(tr) | set(te) == set(range(10))
    assert np.array_equal(P.split_episodes(10, 0.2, seed=1)[1], te)
    assert len(P.split_episodes(2, 0.9, seed=0)[0]) == 1  # always one episode to train on
    with pytest.raises(P.PoseError):
        P.split_episodes(1, 0.2, seed=0)


def test_encoder_is_the_networks_phi():
    from sfjax.agent import networks as nets

    kw = dict(conv_features=(8, 8), conv_kernels=(3, 3), conv_strides=(2, 1), feature_dim=16)
    obs = jax.random.randint(jax.random.PRNGKey(0), (3, 16, 16, 4), 0, 256).astype(jnp.uint8)
    sf = nets.SFNetwork(obs_shape=(16, 16, 4), decoder_widths=(8,), upsample="resize_conv", sf_hidden=8, **kw)
    p = sf.init(jax.random.PRNGKey(1), obs)["params"]
    want = sf.apply({"params": p}, obs, method=sf.phi)
    np.testing.assert_allclose(P.feature_fn(sf)(p["phi"], obs), want, rtol=1e-6, atol=1e-6)
    dqn = nets.DQNNetwork(**kw)
    p = dqn.init(jax.random.PRNGKey(2), obs)["params"]
    _, inter = dqn.apply({"params": p}, obs, capture_intermediates=True, mutable=["intermediates"])
    want = inter["intermediates"]["phi"]["__call__"][0]  # the encoder's output, ReLU included
    got = P.feature_fn(dqn)(p["phi"], obs)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    assert float(got.min()) >= 0.0


# ---- a run directory --------------------------------------------------------------------------


def _make_run(run_dir, overrides, chunks=(1,)):
    """A run directory as sfjax.train writes one: config.yaml (train.run's), then checkpoints
    (the loop's Checkpoints.save with its meta) of stage 0's initial TrainState, with params['phi']
    moved so that a checkpoint differs from a fresh init."""
    from sfjax.agent import trainer
    from sfjax.checkpoints import Checkpoints

    cfg = cli.compose(overrides)
    setup = cli.build(cfg)
    os.makedirs(run_dir, exist_ok=True)
    saved = cli.train_config(cfg)
    saved["method"], saved["maps"] = setup.method, list(setup.maps)
    OmegaConf.save(OmegaConf.create(saved), os.path.join(run_dir, cli.CONFIG))
    env = cli_loop.make_env(setup.sources[0], setup.env_overrides[0])
    stage = trainer.make_stage(setup.agent, setup.net, setup.run, env, 0, [])
    ts = stage.init(jax.random.PRNGKey(setup.run.seed))
    ckpts = Checkpoints(os.path.join(run_dir, "checkpoints"), keep=setup.checkpoint.keep)
    states = []
    for pos in chunks:
        params = dict(ts.params, phi=jax.tree_util.tree_map(lambda x: x * (1.0 + 0.1 * pos), ts.params["phi"]))
        ts = ts.replace(params=params)
        meta = dict(
            position=pos,
            stage=0,
            chunk=pos,
            stage_done=False,
            steps_before=0,
            env_steps=20 * pos,
            next_eval=60,
            updates=0,
            metrics_bytes=0,
            wall_time=0.0,
            finished=False,
        )
        ckpts.save(pos, ts, meta)
        states.append(jax.device_get(ts))
    ckpts.close()
    return setup, states


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("pose_run"))
    setup, states = _make_run(d, TINY, chunks=(1, 2))
    return d, setup, states


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


@pytest.mark.xdist_group("pose_tiny_run")  # one tiny_run a test run
def test_load_run_restores_the_latest_checkpoint_exactly(tiny_run):
    d, setup, states = tiny_run
    full = P.load_run(d)
    assert full.k == 0 and full.position == 2 and full.meta["env_steps"] == 40
    assert jax.tree_util.tree_structure(full.params) == jax.tree_util.tree_structure(states[-1].params)
    assert _leaves_equal(full.params, states[-1].params)
    assert not _leaves_equal(full.params["phi"], states[0].params["phi"])
    part = P.load_run(d, restore="params")
    assert _leaves_equal(part.params, full.params)
    with pytest.raises(P.PoseError, match="stage"):
        P.load_run(d, stage=1)
    with pytest.raises(P.PoseError, match="num_seeds=1"):
        P.load_run(d, seed_index=1)
    with pytest.raises(P.PoseError, match="no config.yaml"):
        P.load_run(os.path.dirname(d))


def test_seed_index_of_a_vmapped_run(tmp_path):
    _, states = _make_run(str(tmp_path), TINY + ["run.num_seeds=2"], chunks=(1,))
    for i in (0, 1):
        got = P.load_run(str(tmp_path), seed_index=i, restore="params").params
        assert _leaves_equal(got, jax.tree_util.tree_map(lambda x: x[i], states[0].params))


@pytest.mark.slow  # the CLI over the library calls the default run checks one by one
@pytest.mark.xdist_group("pose_tiny_run")  # one tiny_run a test run
def test_cli_end_to_end(tiny_run, tmp_path):
    d, setup, _ = tiny_run
    out = tmp_path / "out"
    rep = P.main([d, "--episodes", "12", "--mlp-steps", "200", "--out", str(out)])
    with open(out / "pose.json") as f:
        js = json.load(f)
    assert os.path.getsize(out / "pose.png") > 10_000
    with open(out / "pose.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    assert js["command"].startswith("python -m sfjax.pose ") and js["run_dir"] == d
    assert js["stage"] == 0 and js["map"] == js["stage_map"] == "map1"
    assert js["checkpoint"]["position"] == 2 and js["checkpoint"]["env_steps"] == 40
    data = js["data"]
    assert data["episodes"] == 12 and data["heldout_episodes"] == 2 and data["train_episodes"] == 10
    assert data["train_samples"] + data["heldout_samples"] == data["samples"] > 12
    assert data["seed"] not in (setup.run.seed, setup.run.test_seed)
    assert data["max_steps"] <= 20 and data["episodes_reaching_goal"] >= 10  # A* on map1
    assert js["features"]["dim"] == setup.net.feature_dim
    for name in ("phi", "random_phi", "mean_pose"):
        for split in ("heldout", "train"):
            r = js["results"][name][split]
            for key in (
                "position_rmse_m",
                "position_median_m",
                "position_mean_m",
                "heading_median_deg",
                "heading_mean_deg",
            ):
                assert math.isfinite(r[key]) and r[key] >= 0, (name, split, key)
    assert js["heldout"]["position_rmse_m"] == js["results"]["phi"]["heldout"]["position_rmse_m"]
    assert rep["results"]["phi"]["heldout"] == js["results"]["phi"]["heldout"]
    # the learned φ fits its training samples far better than the mean pose does
    assert js["results"]["phi"]["train"]["position_rmse_m"] < js["results"]["mean_pose"]["train"]["position_rmse_m"]

    loaded = P.load_run(d)
    with pytest.raises(P.PoseError, match="--map"):
        P.analyse(loaded, map_name="no_such_map")
    with pytest.raises(P.PoseError, match="--seed"):
        P.analyse(loaded, seed=setup.run.test_seed)


def test_cli_errors_exit_2(tmp_path):
    p = subprocess.run(
        [sys.executable, "-m", "sfjax.pose", str(tmp_path / "nothing")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )
    assert p.returncode == 2 and "sfjax.pose: error:" in p.stderr and "no such run directory" in p.stderr
