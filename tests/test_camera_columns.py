"""The column caster (``renderer="columns"``): the fused caster's depth and geom ids, per image column.

* Geometry: depth (within 1e-4 m), geom ids and hit masks equal to ``cast_fused`` at random poses
  (anywhere in free cells, 2 cm from walls included; arbitrary headings) and at poses 0.12 m in
  front of cubes, on map1, map3, map5, and on worlds whose cubes or walls are lower than the lens
  (their tops are seen: the general per-pixel path); on a hand-made scene with what our mazes
  lack (overlapping boxes with coplanar faces, i.e. exact ties; a floating box seen from below;
  a finite floor whose edge is seen; two spheres, one around the lens).
* Against MuJoCo's C ``mj_ray`` (as tests/test_camera.py checks the fused caster).
* Observations: env.render and env.frame of gray, rgb, depth and Kinect-noised depth agree
  with the fused renderer's.
* What it refuses: a camera that is not level, a rotated box.

32x32 frames; one ``make_env`` per model (~3 s on CPU), cached.
"""

import copy
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sfjax
from sfjax.mazes import camera, camera_columns
from test_camera import HAND, mj_reference

N = 32
PI = np.pi
WORLDS = {  # id -> (map, overrides); the lens is at 0.3 m
    "map1": ("map1", {}),
    "map3": ("map3", {}),
    "map5": ("map5", {}),
    "map3_low_cubes": ("map3", {"object_height": 0.2}),  # cube tops seen from above
    "map1_low_walls": ("map1", {"wall_height": 0.25, "object_height": 0.5}),  # wall tops seen
}


@functools.lru_cache(maxsize=None)
def get_env(name, renderer, image_size=N, **kw):
    return sfjax.make_env(name, renderer=renderer, image_size=image_size, **kw)


def env_pair(world, **kw):
    name, over = WORLDS[world]
    return get_env(name, "fused", **over, **kw), get_env(name, "columns", **over, **kw)


def poses_of(env, n_random=40, seed=0):
    """Random poses anywhere in free cells (2 cm from the cell edges, so next to walls too),
    any heading; and poses 0.12 m in front of every cube's face, looking at it or past it."""
    rng = np.random.default_rng(seed)
    lay = env.layout
    h = lay.shape[0]
    free = np.argwhere(~lay.blocked)
    cells = free[rng.integers(0, len(free), n_random)]
    out = [
        np.stack(
            [
                cells[:, 1] + rng.uniform(0.02, 0.98, n_random),
                h - 1 - cells[:, 0] + rng.uniform(0.02, 0.98, n_random),
                rng.uniform(-PI, PI, n_random),
            ],
            -1,
        )
    ]
    for r, c, _ in lay.objects:
        x, y = lay.cell_center(r, c)
        for dr, dc, yaw in ((0, 1, PI), (0, -1, 0.0), (1, 0, PI / 2), (-1, 0, -PI / 2)):  # from E, W, S, N
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < lay.shape[1] and not lay.blocked[rr, cc]:
                # the cube face is 0.4 m from its centre; the lens 0.52 m
                out.append([[x + 0.52 * dc, y - 0.52 * dr, yaw + rng.uniform(-0.6, 0.6)]])
    return np.concatenate(out).astype(np.float32)


def cast_batch(env, poses):
    def one(p):
        d = env._place(p)
        depth, gid = env.cast(d)
        pos, mat = env.camera_pose(d)
        return depth, gid, pos, mat

    return [np.asarray(x) for x in jax.jit(jax.vmap(one))(jnp.asarray(poses))]


def assert_same_cast(d_f, g_f, d_c, g_c, what=""):
    np.testing.assert_array_equal(g_c >= 0, g_f >= 0, err_msg=f"{what}: hit masks differ")
    np.testing.assert_array_equal(g_c, g_f, err_msg=f"{what}: geom ids differ")
    np.testing.assert_array_equal(d_c[g_c < 0], 0.0)
    np.testing.assert_allclose(d_c, d_f, atol=1e-4, rtol=0, err_msg=what)


@pytest.mark.parametrize("world", list(WORLDS))
def test_columns_equals_fused(world):
    fused, cols = env_pair(world)
    poses = poses_of(fused)
    if world in HAND:
        poses = np.concatenate([np.array(list(HAND[world].values()), np.float32), poses])
    d_f, g_f, pos, mat = cast_batch(fused, poses)
    d_c, g_c, _, _ = cast_batch(cols, poses)
    assert_same_cast(d_f, g_f, d_c, g_c, world)
    # the poses see every kind of surface, and sky
    names = {cols.mj_model.geom(int(g)).name.split("_")[0] for g in np.unique(g_c[g_c >= 0])}
    assert names == {"floor", "wall", "obj", "goal"}, names
    assert (g_c < 0).any()
    # the worlds exercise both paths: boxes whose z-extent holds the lens (one reduction per
    # column and height), and boxes below the lens, whose tops are seen (per-pixel slab test)
    cs = cols.column_scene
    low = WORLDS[world][1]
    assert bool(cs.groups) and (cs.slow_id.size > 0) == bool(low)
    if low:
        q = pos[:, None, :] + d_c[..., None] * (cols.rays[None] @ np.swapaxes(mat, 1, 2))
        top_z = np.full(cols.mj_model.ngeom, np.nan)
        top_z[cs.slow_id] = cs.slow_hi[:, 2]
        top = (g_c >= 0) & (np.abs(q[..., 2] - top_z[np.maximum(g_c, 0)]) < 1e-4)
        assert top.sum() > 100, "few box tops seen"


def _model(extra=""):
    return mujoco.MjModel.from_xml_string(f"""<mujoco><worldbody>
      <geom name="floor" type="plane" pos="0 0 0" size="4 3 0.1"/>
      <geom name="wall" type="box" pos="3 0 0.75" size="0.5 2 0.75"/>
      <geom name="flush" type="box" pos="2.75 0.5 0.4" size="0.25 0.5 0.4"/>
      <geom name="low" type="box" pos="0 -1.5 0.1" size="0.5 0.3 0.1"/>
      <geom name="floating" type="box" pos="-1.5 1 0.9" size="0.4 0.4 0.3"/>
      <geom name="ball" type="sphere" pos="0 1.5 0.4" size="0.4"/>
      <geom name="bubble" type="sphere" pos="-1 -1 0.3" size="0.35"/>
      {extra}
    </worldbody></mujoco>""")


def test_columns_equals_fused_on_a_scene_with_ties_floating_boxes_and_plane_edges():
    """'flush' overlaps 'wall' with a coplanar face (x = 2.5) and no other visible face: rays hit
    both at the same t and the lower geom id wins in both casters, so it is never seen. The floor ends at |x| = 4, |y| = 3 (seen beyond the
    open sides); 'floating' is seen from below; the lens may be inside 'bubble' or a box's
    footprint (the box is not hit from inside)."""
    m = _model()
    scene = camera.Scene.from_model(m, exclude_body=-1)
    rays = camera.pixel_rays(24, 24, 90.0)
    cam_z = 0.3
    cs = camera_columns.ColumnScene.from_scene(scene, rays, 24, 24, cam_z, np.array([0, 0, 1.0]))
    assert [len(g[4]) for g in cs.groups] == [1, 1] and cs.slow_id.size == 2  # wall, flush | low, floating
    local = np.array([[0, 0, -1], [-1, 0, 0], [0, 1, 0]], np.float32)  # the egocentric camera's axes
    rng = np.random.default_rng(1)
    n = 96
    xy = rng.uniform([-3.5, -2.8], [2.4, 2.8], (n, 2))
    xy[:8] = [[-1, -1], [-0.9, -1.1], [0.1, -1.5], [-1.5, 1.1], [1.0, 0.5], [1.0, -0.5], [2.0, 0.0], [0.0, 0.0]]
    yaw = rng.uniform(-PI, PI, n)
    yaw[4:7] = 0.0  # facing the coplanar faces squarely

    def mats(y):
        c, s = jnp.cos(y), jnp.sin(y)
        return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ local

    pos = jnp.asarray(np.concatenate([xy, np.full((n, 1), cam_z)], 1), jnp.float32)
    mat = jax.vmap(mats)(jnp.asarray(yaw, jnp.float32))
    d_f, g_f = map(np.asarray, jax.jit(jax.vmap(lambda p, r: camera.cast_fused(scene, p, r, rays)))(pos, mat))
    d_c, g_c, code = map(np.asarray, jax.jit(jax.vmap(lambda p, r: camera_columns.cast_columns(cs, p, r)))(pos, mat))
    assert_same_cast(d_f, g_f, d_c, g_c, "hand-made scene")
    gid = {m.geom(i).name: i for i in range(m.ngeom)}
    seen = set(np.unique(g_c[g_c >= 0]))
    assert seen == set(gid.values()) - {gid["flush"]}
    # the tie: on the coplanar face, where both are hit, the lower id ('wall' < 'flush') wins
    dirs = np.asarray(jnp.asarray(rays)[None] @ jnp.swapaxes(mat, 1, 2))
    q = np.asarray(pos)[:, None, :] + d_c[..., None] * dirs
    on_flush = (np.abs(q[..., 0] - 2.5) < 1e-4) & (q[..., 1] > 0) & (q[..., 1] < 1) & (q[..., 2] < 0.8)
    assert on_flush[4:7].sum() > 50 and (g_c[on_flush] == gid["wall"]).all() and gid["wall"] < gid["flush"]
    assert (code[g_c == gid["floating"]] == 5).any()  # its bottom face (normal -z)
    assert (code[g_c == gid["low"]] == 4).any()  # its top face
    assert (g_c[0] == gid["bubble"]).all()  # inside the sphere: it fills the view
    assert ((g_c < 0) & (np.arange(24 * 24) >= 12 * 24)).any()  # looking down past the floor's edge


@pytest.mark.parametrize("name", ["map1", "map3"])
def test_columns_matches_mujoco_mj_ray(name):
    env = get_env(name, "columns")
    poses = np.array(list(HAND[name].values()), np.float32)
    d, g, _, _ = cast_batch(env, poses)

    def cos_one(p):
        data = env._place(p)
        depth, gid, code = env._cast(data)
        return env._incidence_cosine(data, depth, gid, code)

    cos = np.asarray(jax.jit(jax.vmap(cos_one))(jnp.asarray(poses)))
    for k, pose in enumerate(poses):
        ref = mj_reference(env, pose.astype(np.float64))
        hit = ref["gid"] >= 0
        np.testing.assert_array_equal(g[k] >= 0, hit, err_msg=f"{name} pose {k}")
        err = np.abs(d[k] - ref["depth"])[hit]
        assert (err <= 1e-3).mean() >= 0.995
        assert (g[k] == ref["gid"])[hit].mean() >= 0.995
        unit = ref["vecs"] / np.linalg.norm(ref["vecs"], axis=1, keepdims=True)
        want = np.abs(np.sum(ref["normal"] * unit, 1))[hit]
        assert (np.abs(cos[k][hit] - want) < 1e-3).mean() >= 0.99


@pytest.mark.parametrize("obs, noise", [("gray", "none"), ("rgb", "none"), ("depth", "none"), ("depth", "kinect")])
def test_columns_env_frames_equal_fused(obs, noise):
    """reset / frame / render through the env: the same observations as the fused renderer
    (colours may differ by one level where XLA rounds a product differently: at most 1e-3 of
    pixels; Kinect noise, drawn from the same keys, may flip a pixel's validity or a disparity
    step where a depth differs in its last bit)."""
    fused, cols = env_pair("map5", obs=obs, depth_noise=noise)
    poses = poses_of(fused, n_random=12, seed=3)

    def one(env, p):
        s = env.reset(jax.random.PRNGKey(7), p)
        rgb, depth = env.render(s)
        return s.obs, rgb, depth

    f = [np.asarray(x) for x in jax.jit(jax.vmap(functools.partial(one, fused)))(jnp.asarray(poses))]
    c = [np.asarray(x) for x in jax.jit(jax.vmap(functools.partial(one, cols)))(jnp.asarray(poses))]
    assert c[0].shape == f[0].shape == (len(poses), *cols.observation_shape) and c[0].dtype == f[0].dtype
    for what, a, b in zip(("obs", "render rgb", "render depth"), f, c):
        diff = np.abs(a.astype(np.float64) - b.astype(np.float64))
        if what == "obs" and obs == "depth" and noise == "kinect":
            assert (diff <= 1e-4).mean() >= 0.999, what
        elif a.dtype == np.uint8:
            assert (diff > 0).mean() <= 1e-3 and (diff > 1).mean() <= 1e-4, what
        else:
            np.testing.assert_allclose(b, a, atol=1e-4, rtol=0, err_msg=what)
    assert (c[2] > 0).any() and (c[2] == 0).any()


def test_columns_compiles_once():
    env = get_env("map1", "columns")
    traces = []

    @jax.jit
    def render(p):
        traces.append(1)
        return jax.vmap(lambda q: env._render(env._place(q)))(p)

    for seed in range(3):
        jax.block_until_ready(render(jnp.asarray(poses_of(env, n_random=4, seed=seed)[:4])))
    assert len(traces) == 1


def test_columns_refuses_a_tilted_camera_and_rotated_boxes():
    env = get_env("map1", "columns")
    tilted = env.mjcf.replace('xyaxes="0 -1 0 0 0 1"', 'xyaxes="0 -1 0 0.2 0 1"')
    assert tilted != env.mjcf
    with pytest.raises(ValueError, match="not level.*renderer='fused'"):
        copy.copy(env).set_model(mujoco.MjModel.from_xml_string(tilted))  # copies: cached envs stay intact
    turned = env.mjcf.replace('name="wall_0" type="box"', 'name="wall_0" type="box" euler="0 0 0.3"')
    with pytest.raises(ValueError, match="rotated.*renderer='mjx_ray'"):
        copy.copy(env).set_model(mujoco.MjModel.from_xml_string(turned))
    with pytest.raises(ValueError, match="renderer='raster' is not one of fused, columns, mjx_ray"):
        sfjax.make_env("map1", renderer="raster")
