"""The Kinect depth model: range limits, distance-dependent noise, disparity quantisation,
grazing-angle and edge dropout, determinism; and the env's noisy depth frames (map6).

The model is checked on synthetic images whose answer is known (constant depth, a depth step,
chosen incidence angles); every call goes through one jitted function per config."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfjax
from sfjax.mazes import camera
from sfjax.mazes import depth_noise as dn

CFG = dn.KinectConfig()
FB = CFG.focal_px * CFG.baseline  # px m


@functools.lru_cache(maxsize=None)
def _jitted(cfg):
    return jax.jit(functools.partial(dn.kinect, cfg=cfg))


def kinect(depth, cos=None, cfg=CFG, seed=0):
    depth = jnp.asarray(depth, jnp.float32)
    cos = jnp.ones_like(depth) if cos is None else jnp.asarray(cos, jnp.float32)
    out = _jitted(cfg)(jax.random.PRNGKey(seed), depth, cos)
    assert out.dtype == jnp.float32 and out.shape == depth.shape
    return np.asarray(out)


def sigma(z, cfg=CFG):
    return cfg.sigma_a + cfg.sigma_b * (z - cfg.sigma_z0) ** 2


def quantised_moments(z, cfg=CFG):
    """Exact mean and std of fb / (round(fb / z' / step) step) for z' ~ N(z, sigma(z))."""
    s, step, fb = sigma(z, cfg), cfg.disparity_step, cfg.focal_px * cfg.baseline
    cdf = lambda x: 0.5 * (1 + math.erf((x - z) / (s * math.sqrt(2))))
    k0 = round(fb / z / step)
    ks = np.arange(k0 - 60, k0 + 61)
    # disparity level k <=> z' in (fb / ((k + 1/2) step), fb / ((k - 1/2) step)]
    p = np.array([cdf(fb / ((k - 0.5) * step)) - cdf(fb / ((k + 0.5) * step)) for k in ks])
    assert p.sum() == pytest.approx(1.0, abs=1e-9)
    values = fb / (ks * step)
    mean = (p * values).sum()
    return mean, math.sqrt((p * (values - mean) ** 2).sum())


# ---- range ----------------------------------------------------------------------------------


def test_out_of_range_depths_become_missing():
    cfg = dataclasses.replace(CFG, edge_drop=0.0)  # blocks of different depth: no edge dropout here
    depths = [0.0, 0.3, 0.45, 0.55, 2.0, 4.4, 4.6, 6.0, 12.0]
    img = np.repeat(np.array(depths, np.float32), 8)[:, None] * np.ones((1, 16), np.float32)
    out = kinect(img, cfg=cfg)
    for i, z in enumerate(depths):
        block = out[8 * i : 8 * (i + 1)]
        if cfg.min_range <= z <= cfg.max_range:
            assert (block > 0).all(), z
            assert np.abs(block - z).max() < 6 * sigma(z) + z * z * cfg.disparity_step / FB, z
        else:
            assert (block == 0).all(), z
    assert np.isfinite(out).all()


# ---- axial noise ----------------------------------------------------------------------------


def test_noise_std_follows_the_sigma_formula_before_quantisation():
    """With a negligible disparity step the output is the Gaussian itself: std = sigma(z)."""
    cfg = dataclasses.replace(CFG, disparity_step=1e-4)
    stds = {}
    for z in (1.0, 4.0):
        out = kinect(np.full((128, 128), z), cfg=cfg, seed=1)
        assert (out > 0).all()
        stds[z] = out.std()
        n = out.size
        assert stds[z] == pytest.approx(sigma(z), rel=0.03), z  # SE of a std ~ 1 / sqrt(2n) = 0.6 %
        assert out.mean() == pytest.approx(z, abs=4 * sigma(z) / math.sqrt(n))  # unbiased
    assert stds[4.0] / stds[1.0] == pytest.approx(sigma(4.0) / sigma(1.0), rel=0.05)  # ~14x
    assert stds[4.0] > 10 * stds[1.0]


def test_noise_std_with_quantisation_matches_the_exact_prediction():
    for z in (1.0, 2.3, 4.0):
        out = kinect(np.full((128, 128), z), seed=2)
        mean, std = quantised_moments(z)
        assert out.std() == pytest.approx(std, rel=0.05), z
        assert out.mean() == pytest.approx(mean, abs=4 * std / math.sqrt(out.size)), z
    # the default model's 4 m noise is an order of magnitude above its 1 m noise
    assert kinect(np.full((128, 128), 4.0)).std() > 8 * kinect(np.full((128, 128), 1.0)).std()


def test_quantisation_levels_are_disparity_steps():
    z = 4.0
    out = kinect(np.full((128, 128), z), seed=3)
    levels = np.unique(out)
    assert 3 <= len(levels) <= 9
    k = FB / (levels * CFG.disparity_step)  # every output is fb / (k * step) for an integer k
    np.testing.assert_allclose(k, np.round(k), atol=1e-3)
    ks = np.sort(np.round(k).astype(int))
    np.testing.assert_array_equal(np.diff(ks), 1)  # consecutive disparity levels
    # neighbouring depths are one disparity step apart: dz = z^2 step / fb (4.6 cm at 4 m)
    np.testing.assert_allclose(np.diff(levels), z * z * CFG.disparity_step / FB, rtol=0.05)
    # ... and 16x finer at 1 m
    near = np.unique(kinect(np.full((128, 128), 1.0), seed=3))
    np.testing.assert_allclose(np.diff(near), CFG.disparity_step / FB, rtol=0.01)
    # the histogram is the quantised Gaussian's
    _, counts = np.unique(out, return_counts=True)
    p = counts / out.size
    s, step = sigma(z), CFG.disparity_step
    cdf = lambda x: 0.5 * (1 + math.erf((x - z) / (s * math.sqrt(2))))
    want = np.array([cdf(FB / ((kk - 0.5) * step)) - cdf(FB / ((kk + 0.5) * step)) for kk in np.round(k)])
    np.testing.assert_allclose(p, want, atol=0.02)


# ---- dropout --------------------------------------------------------------------------------


def test_grazing_angle_pixels_are_dropped():
    limit = CFG.grazing_deg
    angles = np.array([0.0, 45.0, limit - 2, limit + 2, 85.0, 89.9])
    cos = np.repeat(np.cos(np.radians(angles)), 8)[:, None] * np.ones((1, 16))
    out = kinect(np.full(cos.shape, 2.0), cos)
    for i, a in enumerate(angles):
        block = out[8 * i : 8 * (i + 1)]
        assert (block > 0).all() if a < limit else (block == 0).all(), a


@pytest.mark.parametrize("drop", [CFG.edge_drop, 0.2, 0.0, 1.0])
def test_edges_are_dropped_with_the_configured_probability(drop):
    cfg = dataclasses.replace(CFG, edge_drop=drop)
    img = np.full((256, 64), 1.0, np.float32)
    img[:, 32:] = 2.0  # a 1 m jump between columns 31 and 32
    img[:128, 48] = 2.05  # a 5 cm step is no edge (threshold 10 cm)
    rates = []
    for seed in range(4):
        out = kinect(img, cfg=cfg, seed=seed)
        edge = np.zeros(img.shape, bool)
        edge[:, 31:33] = True
        assert (out[~edge] > 0).all()  # everything else is kept
        rates.append((out[edge] == 0).mean())
    rate = float(np.mean(rates))  # 4 x 512 edge pixels: SE <= 0.011
    assert rate == pytest.approx(drop, abs=0.05)


# ---- randomness -----------------------------------------------------------------------------


def test_deterministic_for_a_key_different_across_keys():
    img = np.full((64, 64), 2.5, np.float32)
    img[:, 40:] = 1.2
    a, b, c = kinect(img, seed=5), kinect(img, seed=5), kinect(img, seed=6)
    np.testing.assert_array_equal(a, b)
    assert (a != c).mean() > 0.3
    assert ((a == 0) != (c == 0)).any()  # edge dropout is random too


# ---- through the env ------------------------------------------------------------------------


def test_depth_noise_needs_depth_obs():
    with pytest.raises(ValueError, match="depth_noise"):
        sfjax.make_env("map6", obs="gray", depth_noise="kinect")


@functools.lru_cache(maxsize=None)
def map6_frames(**kw):
    env = sfjax.make_env("map6", obs="depth", depth_noise="kinect", **kw)

    def one(key):
        s = env.reset(key)
        depth, gid = env.cast(s.data)
        pos, mat = env.camera_pose(s.data)
        cos = camera.incidence_cosine(env.scene, pos, mat, env.rays, depth, gid)
        _, clean = env.render(s)
        return s.obs, clean, cos.reshape(clean.shape)

    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    return env, *map(np.asarray, jax.jit(jax.vmap(one))(keys))


def test_env_kinect_frames():
    env, obs, clean, cos = map6_frames()
    n = env.config.image_size
    assert env.config.obs == "depth" and env.obs_dtype == jnp.float32
    assert obs.dtype == np.float32 and obs.shape == (6, n, n, 4)
    assert np.isfinite(obs).all()
    frame = obs[..., 0]
    for c in range(1, 4):
        np.testing.assert_array_equal(obs[..., c], frame)  # reset stacks one frame
    assert (frame == 0).any(axis=(1, 2)).all()  # every frame has missing returns
    assert (frame > 0).mean() > 0.5
    k = env.config.kinect
    assert k == CFG
    # missing wherever the clean depth is out of range (sky included) or the surface is grazing
    out = (clean < k.min_range) | (clean > k.max_range) | (cos < np.cos(np.radians(k.grazing_deg)))
    assert out.any()
    assert (frame[out] == 0).all()
    # elsewhere, a return is the clean depth up to noise and one disparity step
    ret = frame > 0
    err = np.abs(frame - clean)[ret]
    z = clean[ret]
    assert (err < 5 * sigma(z) + z * z * k.disparity_step / FB).all()
    assert err.max() > 0  # it is noisy
    # and most returns differ from the clean depth
    assert (frame != clean).mean() > 0.3


def test_env_kinect_config_overrides_reach_the_model():
    env, obs, clean, cos = map6_frames(max_range=3.0, edge_drop=0.0)
    k = env.config.kinect
    assert (k.max_range, k.edge_drop) == (3.0, 0.0)
    frame = obs[..., 0]
    assert (frame[clean > 3.0] == 0).all() and (clean > 3.0).any()
    # without edge dropout every in-range, non-grazing pixel returns
    keep = (clean >= k.min_range) & (clean <= 3.0) & (cos >= np.cos(np.radians(k.grazing_deg)))
    assert keep.mean() > 0.2
    assert (frame[keep] > 0).all()
