"""The first-person camera, checked against MuJoCo itself.

* Geometry: the fused slab caster against MuJoCo's C ``mj_ray`` cast through the ``egocentric``
  camera's pixel centres (built here from ``cam_fovy``/``cam_xpos``/``cam_xmat``, not from
  ``camera.pixel_rays``), at random and hand-picked poses on map1 and map3; and against the
  ``mjx_ray`` reference renderer on a vmapped batch of poses.
* The depth convention (z-depth along the camera axis, not distance along the ray).
* ``Scene.from_model`` refusing what the fused caster cannot draw.
* RGB semantics (walls, floor, objects, goal, sky), gray = luma, and the camera's fovy.

Costs: one ``make_env`` per model (~10 s on CPU: ``set_model`` compiles ``mjx.forward`` per model;
envs differing only in image size, renderer or fovy reuse it) and one jitted batch per map;
everything is cached at module level.
"""

import copy
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sfjax
from sfjax.mazes import camera, world

N = 64
KEY = jax.random.PRNGKey(0)
PI = np.pi

# Hand-picked (x, y, yaw) poses; cell (r, c) of an H-row map spans x in [c, c+1], y in [H-r-1, H-r].
HAND = {
    "map1": {  # 8 x 8; goal (3, 4) at (4.5, 4.5); cubes a (1, 1), b (4, 1), c (6, 5)
        "goal": (4.5, 3.45, PI / 2),  # 0.95 m south of the goal sphere, looking at it
        "wall_square": (1.6, 2.5, PI),  # facing the west border wall squarely, lens 0.5 m from it
        "wall_oblique": (1.3, 4.6, 2.3),  # 0.3 m from the west wall, looking at it obliquely
        "cube_a": (2.3, 6.45, PI - 0.35),  # lens 0.3 m from cube a (red)
        "cube_c": (5.5, 2.25, -PI / 2 + 0.5),  # lens ~0.26 m from cube c (yellow)
        "corridor": (1.5, 2.5, 0.05),  # down the 5.5 m bottom corridor: sky above the far wall
    },
    "map3": {  # 12 x 12; goal (3, 8) at (8.5, 8.5); cubes a..f
        "goal": (8.5, 7.2, PI / 2 + 0.15),
        "cube_b": (9.45, 8.6, PI / 2 - 0.2),  # lens ~0.4 m from cube b (blue)
        "door": (2.5, 5.5, 0.35),  # in the west door, looking across the room
        "wall_corner": (1.28, 10.5, 2.8),  # 0.28 m from the west wall of the top-left room
        "room_e": (6.3, 1.4, 0.9),  # bottom-right room, towards cube e
        "room_df": (1.5, 1.5, 0.8),  # bottom-left room, towards cube d
    },
}
N_RANDOM = 3


@functools.lru_cache(maxsize=None)
def get_env(name, **kw):
    kw.setdefault("renderer", "fused")  # this file tests the fused caster (columns: test_camera_columns.py)
    return sfjax.make_env(name, image_size=kw.pop("image_size", N), **kw)


def _one(env, pose):
    s = env.reset(KEY, pose)
    depth, gid = env.cast(s.data)
    pos, mat = env.camera_pose(s.data)
    cos = camera.incidence_cosine(env.scene, pos, mat, env.rays, depth, gid)
    rgb, depth_img = env.render(s)
    return dict(depth=depth, gid=gid, pos=pos, mat=mat, cos=cos, gray=s.obs, rgb=rgb, depth_img=depth_img)


def render_batch(env, poses):
    out = jax.jit(jax.vmap(functools.partial(_one, env)))(jnp.asarray(poses, jnp.float32))
    return {k: np.asarray(v) for k, v in out.items()}


def pixel_dirs_cam(h, w, fovy_deg):
    """Pixel-centre directions in the camera frame, written out independently of camera.pixel_rays:
    pixel (i, j) (row 0 at the top) -> (u, v, -1) with the image plane at distance 1."""
    t = np.tan(np.radians(fovy_deg) / 2)
    out = np.zeros((h, w, 3))
    for i in range(h):
        for j in range(w):
            out[i, j] = ((2 * (j + 0.5) / w - 1) * t * w / h, (1 - 2 * (i + 0.5) / h) * t, -1.0)
    return out.reshape(-1, 3)


def mj_reference(env, pose):
    """MuJoCo's own answer at ``pose``: camera frame after mj_forward, then C mj_ray per pixel."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:3] = pose
    mujoco.mj_forward(m, d)
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "egocentric")
    robot = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "robot")
    pos = d.cam_xpos[cid].copy()
    mat = d.cam_xmat[cid].reshape(3, 3).copy()
    n = env.config.image_size
    vecs = pixel_dirs_cam(n, n, float(m.cam_fovy[cid])) @ mat.T
    x, r, gid, normal = np.zeros(n * n), np.zeros(n * n), np.zeros(n * n, np.int32), np.zeros((n * n, 3))
    g1, nrm = np.zeros(1, np.int32), np.zeros(3)
    for k, vec in enumerate(vecs):
        x[k] = mujoco.mj_ray(m, d, pos, vec, None, 1, robot, g1)  # vec as the env builds it
        gid[k] = g1[0]
        unit = vec / np.linalg.norm(vec)
        r[k] = mujoco.mj_ray(m, d, pos, unit, None, 1, robot, g1, nrm)  # metric distance along the ray
        assert g1[0] == gid[k]
        normal[k] = nrm
    return dict(pos=pos, mat=mat, vecs=vecs, x=x, r=r, gid=gid, normal=normal, depth=np.where(gid < 0, 0.0, x))


@functools.lru_cache(maxsize=None)
def case(name):
    """Poses, the env's outputs and MuJoCo's reference at every pose of one map."""
    env = get_env(name)
    keys = jax.random.split(jax.random.PRNGKey(123), N_RANDOM)
    random = np.stack([np.asarray(env.sample_pose(k)) for k in keys])
    # arbitrary headings, not just the four start headings
    random[:, 2] = np.random.default_rng(7).uniform(-PI, PI, N_RANDOM)
    labels = list(HAND[name]) + [f"random{i}" for i in range(N_RANDOM)]
    poses = np.concatenate([np.array(list(HAND[name].values())), random]).astype(np.float32)
    out = render_batch(env, poses)
    refs = [mj_reference(env, p.astype(np.float64)) for p in poses]
    return env, labels, poses, out, refs


MAPS = ["map1", "map3"]


# ---- the camera in the model ----------------------------------------------------------------


def test_pixel_rays_are_pixel_centres_row0_top():
    rays = camera.pixel_rays(4, 6, 60.0)
    np.testing.assert_allclose(rays, pixel_dirs_cam(4, 6, 60.0), atol=1e-6)
    grid = rays.reshape(4, 6, 3)
    assert (grid[0, :, 1] > 0).all() and (grid[-1, :, 1] < 0).all()  # row 0 looks up
    assert (grid[:, 0, 0] < 0).all() and (grid[:, -1, 0] > 0).all()  # column 0 looks left
    # the outer pixel edges (not centres) sit on the fovy: centre of row 0 is half a pixel inside
    t = np.tan(np.radians(30))
    assert grid[0, 0, 1] == pytest.approx(t * (1 - 1 / 4))


def test_egocentric_camera_exists_with_configured_fovy():
    env = get_env("map1")
    m = env.mj_model
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "egocentric")
    assert cid >= 0 and cid == env.camera_id
    assert m.cam_bodyid[cid] == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "robot")
    assert (
        m.cam_fovy[cid] == pytest.approx(env.config.world.camera_fovy) == pytest.approx(world.WorldConfig.camera_fovy)
    )
    np.testing.assert_allclose(env.rays, camera.pixel_rays(N, N, world.WorldConfig.camera_fovy))


@pytest.mark.parametrize("name", MAPS)
def test_hand_picked_poses_are_free_cells(name):
    env = get_env(name)
    blocked = env.layout.blocked
    h = env.layout.shape[0]
    for label, (x, y, _) in HAND[name].items():
        assert not blocked[int(h - 1 - np.floor(y)), int(np.floor(x))], label


@pytest.mark.parametrize("name", MAPS)
def test_camera_pose_equals_mujoco_cam_xpos_xmat(name):
    _, labels, _, out, refs = case(name)
    for k, ref in enumerate(refs):
        np.testing.assert_allclose(out["pos"][k], ref["pos"], atol=1e-5, err_msg=labels[k])
        np.testing.assert_allclose(out["mat"][k], ref["mat"], atol=1e-5, err_msg=labels[k])


# ---- geometry against MuJoCo's C ray caster -------------------------------------------------


@pytest.mark.parametrize("name", MAPS)
def test_depth_is_z_depth_along_the_camera_axis(name):
    """mj_ray's x for vec = forward + u right + v up is the z-depth: it equals the metric distance
    along the unit ray times cos(angle to the axis), and the hit point's forward coordinate."""
    _, labels, _, out, refs = case(name)
    for k, ref in enumerate(refs):
        hit = ref["gid"] >= 0
        forward = -ref["mat"][:, 2]
        norm = np.linalg.norm(ref["vecs"], axis=1)
        cos_axis = ref["vecs"] @ forward / norm
        np.testing.assert_allclose(cos_axis, 1 / norm, atol=1e-9)  # forward component of vec is 1
        np.testing.assert_allclose(ref["x"][hit], ref["r"][hit] * cos_axis[hit], atol=1e-6, err_msg=labels[k])
        along_axis = (ref["r"][hit, None] * ref["vecs"][hit] / norm[hit, None]) @ forward
        np.testing.assert_allclose(ref["x"][hit], along_axis, atol=1e-6, err_msg=labels[k])
        # and the env's depth is that z-depth, not the Euclidean distance
        close = np.abs(out["depth"][k] - ref["depth"]) < 1e-3
        assert close.mean() > 0.995, labels[k]
        off_axis = hit & (cos_axis < 0.9)
        assert off_axis.sum() > 100
        assert (np.abs(out["depth"][k][off_axis] - ref["r"][off_axis]) > 0.05 * ref["r"][off_axis]).all()


def test_z_depth_of_a_wall_faced_squarely_is_constant():
    env, labels, _, out, refs = case("map1")
    k = labels.index("wall_square")
    # facing west, the wall face at x = 1: every pixel that sees it sees it at the same z-depth
    lens_x = float(out["pos"][k][0])
    wall = np.array([env.mj_model.geom(int(g)).name.startswith("wall_") for g in out["gid"][k]])
    assert wall.mean() > 0.5 and wall[0]  # most of the view, the top-left corner included
    np.testing.assert_allclose(out["depth"][k][wall], lens_x - 1.0, atol=1e-5)
    np.testing.assert_allclose(out["depth_img"][k].reshape(-1)[wall], lens_x - 1.0, atol=1e-5)
    # while the distance along the corner ray is depth * |(u, v, -1)| = depth * sqrt(1 + 2 t^2)
    t = np.tan(np.radians(env.config.world.camera_fovy / 2)) * (1 - 1 / N)
    assert refs[k]["r"][0] == pytest.approx((lens_x - 1.0) * np.sqrt(1 + 2 * t * t), abs=1e-6)


@pytest.mark.parametrize("name", MAPS)
def test_fused_matches_mujoco_mj_ray(name):
    env, labels, _, out, refs = case(name)
    for k, ref in enumerate(refs):
        hit_ref, hit = ref["gid"] >= 0, out["gid"][k] >= 0
        np.testing.assert_array_equal(hit, hit_ref, err_msg=f"{labels[k]}: hit/no-hit masks differ")
        np.testing.assert_array_equal(out["depth"][k][~hit], 0.0)  # no return reads 0, like a Kinect
        err = np.abs(out["depth"][k] - ref["depth"])[hit]
        assert (err <= 1e-3).mean() >= 0.995, f"{labels[k]}: depth within 1 mm on {(err <= 1e-3).mean():.4f}"
        same = (out["gid"][k] == ref["gid"])[hit]
        assert same.mean() >= 0.995, f"{labels[k]}: geom ids agree on {same.mean():.4f}"
        # render()'s depth image is the same cast, row-major with row 0 at the top
        np.testing.assert_array_equal(out["depth_img"][k].reshape(-1), out["depth"][k])
    # the poses do exercise what they are meant to: sky, goal and every kind of geom
    gids = np.concatenate([o for o in out["gid"]])
    names = {env.mj_model.geom(int(g)).name.split("_")[0] for g in np.unique(gids[gids >= 0])}
    assert names == {"floor", "wall", "obj", "goal"}
    assert (gids < 0).any()


@pytest.mark.parametrize("name", MAPS)
def test_incidence_cosine_matches_mj_ray_normals(name):
    _, labels, _, out, refs = case(name)
    for k, ref in enumerate(refs):
        hit = ref["gid"] >= 0
        unit = ref["vecs"] / np.linalg.norm(ref["vecs"], axis=1, keepdims=True)
        want = np.abs(np.sum(ref["normal"] * unit, 1))[hit]
        ok = np.abs(out["cos"][k][hit] - want) < 1e-3
        assert ok.mean() >= 0.99, f"{labels[k]}: {ok.mean():.4f}"


# ---- fused caster against the mjx.ray reference ---------------------------------------------


def test_fused_matches_mjx_ray_renderer_on_a_batch():
    fused = get_env("map1", image_size=32)
    ref = get_env("map1", image_size=32, renderer="mjx_ray")
    assert ref.config.renderer == "mjx_ray"
    hand = np.array(list(HAND["map1"].values()))
    poses = jnp.asarray(np.concatenate([hand, [[4.5, 5.6, -1.0], [6.5, 1.7, 2.0]]]), jnp.float32)

    def cast_all(env):
        return jax.jit(jax.vmap(lambda p: env.cast(env._place(p))))(poses)

    (d1, g1), (d2, g2) = cast_all(fused), cast_all(ref)
    d1, g1, d2, g2 = map(np.asarray, (d1, g1, d2, g2))
    np.testing.assert_array_equal(g1 >= 0, g2 >= 0)
    np.testing.assert_allclose(d1, d2, atol=1e-4)
    assert (g1 == g2).mean() >= 0.999
    assert (g2 < 0).any() and (g2 >= 0).any()


def test_fused_matches_cast_mjx_at_64():
    env, labels, poses, out, _ = case("map1")
    k = labels.index("goal")
    data = env._place(jnp.asarray(poses[k]))
    pos, mat = env.camera_pose(data)
    depth, gid = jax.jit(camera.cast_mjx, static_argnums=5)(env.mjx_model, data, pos, mat, env.rays, env.robot_body)
    np.testing.assert_array_equal(np.asarray(gid) >= 0, out["gid"][k] >= 0)
    np.testing.assert_allclose(np.asarray(depth), out["depth"][k], atol=1e-4)
    assert (np.asarray(gid) == out["gid"][k]).mean() >= 0.999


# ---- models the fused caster cannot draw ----------------------------------------------------


def _model(body):
    return mujoco.MjModel.from_xml_string(f"""<mujoco><compiler angle="radian"/><worldbody>
      <geom name="floor" type="plane" size="5 5 0.1"/>
      <geom name="ok_box" type="box" pos="2 0 0.5" size="0.5 0.5 0.5"/>
      <geom name="ball" type="sphere" pos="0 2 0.3" size="0.3"/>
      {body}
    </worldbody></mujoco>""")


@pytest.mark.parametrize(
    "body, what",
    [
        ('<geom name="tilted" type="box" pos="0 -2 0.5" size="0.5 0.2 0.5" euler="0 0 0.3"/>', "rotated"),
        ('<geom name="can" type="cylinder" pos="0 -2 0.5" size="0.3 0.5"/>', "CYLINDER"),
        (
            '<body name="cart" pos="0 -2 0.5"><freejoint/><geom name="crate" type="box" size="0.2 0.2 0.2"/></body>',
            "moves",
        ),
        ('<geom name="ramp" type="plane" pos="0 -2 0" size="1 1 0.1" euler="0.2 0 0"/>', "not horizontal"),
    ],
)
def test_scene_refuses_unsupported_models(body, what):
    m = _model(body)
    name = {"rotated": "tilted", "CYLINDER": "can", "moves": "crate", "not horizontal": "ramp"}[what]
    with pytest.raises(ValueError, match="renderer='mjx_ray'") as err:
        camera.Scene.from_model(m, exclude_body=-1)
    assert what in str(err.value) and repr(name) in str(err.value)


def test_scene_accepts_supported_models_and_skips_excluded_and_invisible():
    m = _model(
        '<body name="me"><geom name="mine" type="capsule" size="0.1 0.2"/></body>'
        '<geom name="ghost" type="cylinder" pos="0 -2 0" size="0.3 0.5" rgba="1 1 1 0"/>'
    )
    me = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "me")
    s = camera.Scene.from_model(m, exclude_body=me)  # the capsule is the camera's own body
    assert list(s.box_id) == [1] and list(s.sphere_id) == [2] and list(s.plane_id) == [0]
    np.testing.assert_allclose(s.box_lo, [[1.5, -0.5, 0.0]])
    np.testing.assert_allclose(s.box_hi, [[2.5, 0.5, 1.0]])


def test_scene_lenient_for_mjx_ray_keeps_unsupported_geoms_for_shading_only():
    m = _model(
        '<geom name="can" type="cylinder" pos="0 -2 0.5" size="0.3 0.5"/>'
        '<geom name="tilted" type="box" pos="0 -3 0.5" size="0.5 0.2 0.5" euler="0 0 0.3"/>'
    )
    s = camera.Scene.from_model(m, exclude_body=-1, strict=False)
    assert list(s.box_id) == [1] and list(s.sphere_id) == [2] and list(s.plane_id) == [0]
    tilted = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "tilted")
    c, sn = np.cos(0.3), np.sin(0.3)
    np.testing.assert_allclose(s.geom_mat[tilted], [[c, -sn, 0], [sn, c, 0], [0, 0, 1]], atol=1e-6)


def test_mjx_ray_renderer_takes_a_model_the_fused_caster_refuses():
    """A wall turned by 0.3 rad: the fused env refuses it; the mjx_ray env draws it as MuJoCo does,
    and shades it (and computes the Kinect incidence angle) with the turned face's normal."""
    fused = get_env("map1", image_size=32)
    xml = fused.mjcf.replace('name="wall_0" type="box"', 'name="wall_0" type="box" euler="0 0 0.3"')
    assert xml != fused.mjcf
    with pytest.raises(ValueError, match="rotated.*renderer='mjx_ray'"):
        copy.copy(fused).set_model(mujoco.MjModel.from_xml_string(xml))  # copies: cached envs stay intact
    env = copy.copy(get_env("map1", image_size=32, renderer="mjx_ray"))
    env.set_model(mujoco.MjModel.from_xml_string(xml))
    wall0 = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, "wall_0")
    assert wall0 not in env.scene.box_id
    poses = np.array([[4.5, 5.5, PI / 2], [6.5, 5.6, 1.9]], np.float32)  # looking north at wall_0 (y ~ 7)

    def one(p):
        data = env._place(p)
        depth, gid = env.cast(data)
        pos, mat = env.camera_pose(data)
        return depth, gid, camera.incidence_cosine(env.scene, pos, mat, env.rays, depth, gid)

    depth, gid, cos = map(np.asarray, jax.jit(jax.vmap(one))(jnp.asarray(poses)))
    for k, pose in enumerate(poses):
        ref = mj_reference(env, pose.astype(np.float64))
        hit = ref["gid"] >= 0
        np.testing.assert_array_equal(gid[k] >= 0, hit)
        assert (np.abs(depth[k] - ref["depth"])[hit] <= 1e-3).mean() >= 0.995
        assert (gid[k] == ref["gid"]).mean() >= 0.995
        on = ref["gid"] == wall0
        assert on.sum() > 50
        unit = ref["vecs"] / np.linalg.norm(ref["vecs"], axis=1, keepdims=True)
        want = np.abs(np.sum(ref["normal"] * unit, 1))
        assert (np.abs(cos[k] - want)[on] < 1e-3).mean() >= 0.99


# ---- colours --------------------------------------------------------------------------------


def _classes(env):
    """Geom id -> (class name, base colour): wall, floor, goal, obj_<letter>."""
    cfg = env.config.world
    out = {}
    for g in range(env.mj_model.ngeom):
        name = env.mj_model.geom(g).name
        if name.startswith("wall_"):
            out[g] = ("wall", np.array(cfg.wall_rgba[:3]))
        elif name == world.FLOOR_GEOM:
            out[g] = ("floor", np.array(cfg.floor_rgba[:3]))
        elif name == world.GOAL_GEOM:
            out[g] = ("goal", np.array(cfg.goal_rgba[:3]))
        elif name.startswith("obj_"):
            letter = name.split("_")[1]
            i = int(name.split("_")[2])
            assert env.layout.objects[i][2] == letter
            out[g] = ("obj_" + letter, np.array(world.OBJECT_COLORS[letter]))
    return out


def _defog(rgb_u8, depth):
    """Undo the fog blend: the flat shaded colour (base colour x light x checker)."""
    fog = np.exp(-depth / camera.FOG_DISTANCE)[..., None]
    return (rgb_u8 / 255.0 - camera.SKY * (1 - fog)) / fog


@pytest.mark.parametrize("name", MAPS)
def test_sky_pixels_are_sky_and_only_those(name):
    _, labels, _, out, _ = case(name)
    sky = np.asarray(camera.to_uint8(camera.SKY))
    for k in range(len(labels)):
        rgb = out["rgb"][k].reshape(-1, 3)
        is_sky = (rgb == sky).all(-1)
        np.testing.assert_array_equal(is_sky, out["gid"][k] < 0, err_msg=labels[k])


@pytest.mark.parametrize("name", MAPS)
def test_goal_is_the_only_green_thing(name):
    env, labels, _, out, _ = case(name)
    goal = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, world.GOAL_GEOM)
    for k in range(len(labels)):
        rgb = out["rgb"][k].reshape(-1, 3).astype(int)
        green = rgb[:, 1] - np.maximum(rgb[:, 0], rgb[:, 2]) > 20
        is_goal = out["gid"][k] == goal
        assert not (green & ~is_goal).any(), f"{labels[k]}: green pixels off the goal"
        if is_goal.sum() >= 20:
            # all but the sphere's unlit underside (shading goes to 0 facing away from the light)
            assert green[is_goal].mean() > 0.8, f"{labels[k]}: {green[is_goal].mean():.3f}"
    k = labels.index("goal")
    assert (out["gid"][k] == goal).sum() > 150  # a close look at the goal sphere


@pytest.mark.parametrize("name", MAPS)
def test_every_surface_shows_its_own_colour_up_to_shading(name):
    """Undo the fog, then the hue of each pixel (its colour's direction in RGB, which shading
    and the checker only scale) is nearest to its own geom's base colour among all the classes."""
    env, labels, _, out, _ = case(name)
    classes = _classes(env)
    kinds = sorted({c for c, _ in classes.values()})
    base = {c: col for c, col in classes.values()}
    dirs = np.stack([base[c] / np.linalg.norm(base[c]) for c in kinds])
    seen = set()
    for k in range(len(labels)):
        gid, depth = out["gid"][k], out["depth"][k]
        near = (gid >= 0) & (depth < 6.0)
        col = _defog(out["rgb"][k].reshape(-1, 3), depth)[near]
        own = np.array([kinds.index(classes[g][0]) for g in gid[near]])
        own_base = np.stack([base[kinds[i]] for i in own])
        scale = np.sum(col * own_base, 1) / np.sum(own_base * own_base, 1)
        resid = np.abs(col - scale[:, None] * own_base).max(1)
        assert (resid < 0.03).mean() >= 0.99, labels[k]
        # boxes and the floor: a fraction of the base colour that the light gives a face (0.30 .. 0.94);
        # the sphere's shading runs down to 0 on its underside
        flat = np.array([kinds[i] != "goal" for i in own])
        assert (scale[flat] > 0.28).all() and (scale[flat] < 0.96).all(), labels[k]
        # hue (scale-free) is nearest to the geom's own base colour, wherever there is light to tell
        lit = np.linalg.norm(col, axis=1) > 0.15
        unit = col[lit] / np.linalg.norm(col[lit], axis=1, keepdims=True)
        nearest = np.argmax(unit @ dirs.T, 1)
        assert (nearest == own[lit]).mean() >= 0.99, f"{labels[k]}: {(nearest == own[lit]).mean():.4f}"
        seen |= {kinds[i] for i in own}
    letters = {ch for _, _, ch in env.layout.objects}
    assert {"wall", "floor", "goal"} <= seen
    assert len(seen & {"obj_" + ch for ch in letters}) >= 2


def test_objects_of_hand_picked_poses_have_their_letters_colour():
    env, labels, _, out, _ = case("map1")
    for label, letter in (("cube_a", "a"), ("cube_c", "c")):
        k = labels.index(label)
        g = mujoco.mj_name2id(
            env.mj_model,
            mujoco.mjtObj.mjOBJ_GEOM,
            next(
                env.mj_model.geom(i).name
                for i in range(env.mj_model.ngeom)
                if env.mj_model.geom(i).name.startswith(f"obj_{letter}_")
            ),
        )
        mask = out["gid"][k] == g
        assert mask.mean() > 0.3, label  # the cube fills a good part of the view
        col = _defog(out["rgb"][k].reshape(-1, 3)[mask], out["depth"][k][mask])
        want = np.array(world.OBJECT_COLORS[letter])
        scale = col @ want / (want @ want)
        np.testing.assert_allclose(col, scale[:, None] * want, atol=0.02)


@pytest.mark.parametrize("name", MAPS)
def test_floor_shows_a_1m_checker(name):
    env, labels, _, out, _ = case(name)
    floor = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, world.FLOOR_GEOM)
    base = np.array(env.config.world.floor_rgba[:3])
    parity_all, ratio_all = [], []
    for k in range(len(labels)):
        mask = out["gid"][k] == floor
        dirs = camera.pixel_rays(N, N, env.config.world.camera_fovy) @ out["mat"][k].T
        q = out["pos"][k] + out["depth"][k][:, None] * dirs
        q, col = q[mask], _defog(out["rgb"][k].reshape(-1, 3)[mask], out["depth"][k][mask])
        np.testing.assert_allclose(q[:, 2], 0.0, atol=1e-5)
        interior = np.all(np.abs(q[:, :2] - np.round(q[:, :2])) > 0.02, 1)  # away from the lines
        parity_all.append((np.floor(q[interior, 0]) + np.floor(q[interior, 1])) % 2)
        ratio_all.append((col @ base / (base @ base))[interior])
    parity, ratio = np.concatenate(parity_all), np.concatenate(ratio_all)
    assert (parity == 0).sum() > 500 and (parity == 1).sum() > 500
    light, dark = ratio[parity == 0], ratio[parity == 1]
    # two flat brightnesses, one per checker colour, dark = 0.85 light
    assert light.std() < 0.01 and dark.std() < 0.01
    assert np.median(dark) / np.median(light) == pytest.approx(0.85, abs=0.01)
    assert light.min() > dark.max()


@pytest.mark.parametrize("name", MAPS)
def test_gray_is_the_luma_of_rgb(name):
    _, labels, _, out, _ = case(name)
    for k in range(len(labels)):
        gray = out["gray"][k].astype(float)
        assert gray.shape == (N, N, 4)
        for c in range(1, 4):  # reset stacks the same frame
            np.testing.assert_array_equal(gray[..., c], gray[..., 0])
        luma = out["rgb"][k].astype(float) @ np.array([0.299, 0.587, 0.114])
        assert np.abs(gray[..., 0] - luma).max() <= 1.0, labels[k]


# ---- field of view --------------------------------------------------------------------------


def test_camera_fovy_changes_the_image():
    env90 = get_env("map1", camera_fovy=90.0)
    m = env90.mj_model
    assert m.cam_fovy[env90.camera_id] == pytest.approx(90.0)
    np.testing.assert_allclose(env90.rays, camera.pixel_rays(N, N, 90.0))
    env0, labels, poses, out60, _ = case("map1")
    fovy0 = env0.config.world.camera_fovy
    k = labels.index("goal")
    out90 = render_batch(env90, poses[k : k + 1])
    ref90 = mj_reference(env90, poses[k].astype(np.float64))
    hit = ref90["gid"] >= 0
    np.testing.assert_array_equal(out90["gid"][0] >= 0, hit)
    assert (np.abs(out90["depth"][0] - ref90["depth"])[hit] <= 1e-3).mean() >= 0.995
    assert (out90["rgb"][0] != out60["rgb"][k]).any(-1).mean() > 0.5
    # a wider view shows the goal smaller: pixel area scales as tan^2(fovy0 / 2) / tan^2(fovy / 2)
    goal = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, world.GOAL_GEOM)
    ratio = (out90["gid"][0] == goal).sum() / (out60["gid"][k] == goal).sum()
    assert ratio == pytest.approx(np.tan(np.radians(fovy0 / 2)) ** 2 / np.tan(np.radians(45)) ** 2, rel=0.2)
