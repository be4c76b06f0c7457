"""The first-person camera: ray-cast depth and geom ids, then shading to RGB / grayscale.

Three casters return the same thing, per pixel, the z-depth along the camera axis (0 where nothing
is hit: no return, like a Kinect) and the MuJoCo geom id hit (-1 for none):

* ``"mjx_ray"``: ``jax.vmap(mjx.ray)`` over pixels. Correct for any MJX model; slow.
* ``"fused"``: one slab test per (pixel, static box) with every box unrolled into a single fused
  XLA kernel, plus the floor plane and spheres. It needs what our worlds are made of: world-fixed,
  unrotated boxes, horizontal planes and spheres (``Scene.from_model`` refuses anything else, so
  a custom model falls back to ``"mjx_ray"`` with a clear error rather than a wrong picture).
* ``"columns"`` (``camera_columns.py``): the fused caster's answer with the box work done once per
  image column, for a level camera (our worlds are 2.5-D).

Pixel rays go through pixel centres, row 0 at the top, with the model's ``cam_fovy``; each ray is
``forward + u right + v up`` (forward component 1), so a hit's ray parameter *is* its z-depth, the
depth MuJoCo's renderer reports.

Shading is shared by the casters (it only needs depth and geom id; the column caster hands over
each pixel's face instead of having normals recovered, then ``shade_lit`` is common), so they
agree on colour whenever they agree on geometry: Lambert from one fixed light on flat colours, a
1 m checker on the floor, and mild fog so that distance reads in grayscale too.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

SKY = np.array([0.55, 0.70, 0.90], np.float32)
LIGHT = np.array([0.4, 0.25, 0.88], np.float32) / np.linalg.norm([0.4, 0.25, 0.88])
FOG_DISTANCE = 12.0  # m, e-folding distance of the fog


def pixel_rays(height: int, width: int, fovy_deg: float) -> np.ndarray:
    """Ray directions in the camera frame (x right, y up, -z forward) through pixel centres: [H*W, 3]."""
    t = np.tan(np.deg2rad(fovy_deg) / 2)
    v = (1 - 2 * (np.arange(height) + 0.5) / height) * t
    u = (2 * (np.arange(width) + 0.5) / width - 1) * t * width / height
    uu, vv = np.meshgrid(u, v)  # [H, W]
    return np.stack([uu, vv, -np.ones_like(uu)], -1).reshape(-1, 3).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Scene:
    """Static geometry of a model as the fused caster and the shader need it (numpy constants)."""

    box_lo: np.ndarray  # [B, 3]
    box_hi: np.ndarray  # [B, 3]
    box_id: np.ndarray  # [B]
    plane_z: np.ndarray  # [Q]
    plane_half: np.ndarray  # [Q, 2] rendered half-extent (0: infinite), as MuJoCo
    plane_xy: np.ndarray  # [Q, 2]
    plane_id: np.ndarray  # [Q]
    sphere_c: np.ndarray  # [S, 3]
    sphere_r: np.ndarray  # [S]
    sphere_id: np.ndarray  # [S]
    geom_type: np.ndarray  # [ngeom]
    geom_pos: np.ndarray  # [ngeom, 3]
    geom_mat: np.ndarray  # [ngeom, 3, 3] (static geoms' world orientation)
    geom_size: np.ndarray  # [ngeom, 3]
    geom_rgb: np.ndarray  # [ngeom, 3]
    floor_ids: np.ndarray  # geoms that get the checker pattern

    @staticmethod
    def from_model(m: mujoco.MjModel, exclude_body: int, strict: bool = True) -> "Scene":
        """``strict``: refuse geoms the fused caster cannot trace (for ``mjx_ray`` pass False:
        they are then only shaded, and the fused arrays hold what it could trace)."""
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        boxes, planes, spheres = [], [], []
        for g in range(m.ngeom):
            if m.geom_bodyid[g] == exclude_body or m.geom_rgba[g, 3] == 0:
                continue
            typ, name = int(m.geom_type[g]), m.geom(g).name
            dynamic = m.body_weldid[m.geom_bodyid[g]] != 0
            xmat = d.geom_xmat[g].reshape(3, 3)
            try:
                _check_traceable(typ, name, g, xmat, dynamic)
            except ValueError:
                if strict:
                    raise
                continue
            if typ == mujoco.mjtGeom.mjGEOM_SPHERE:
                spheres.append((d.geom_xpos[g], m.geom_size[g, 0], g))
            elif typ == mujoco.mjtGeom.mjGEOM_BOX:
                c, s = d.geom_xpos[g], m.geom_size[g]
                boxes.append((c - s, c + s, g))
            else:
                planes.append((d.geom_xpos[g], m.geom_size[g, :2], g))
        f32 = lambda x, n: np.asarray(x, np.float32).reshape(-1, n) if n else np.asarray(x, np.float32)
        return Scene(
            box_lo=f32([b[0] for b in boxes], 3),
            box_hi=f32([b[1] for b in boxes], 3),
            box_id=np.array([b[2] for b in boxes], np.int32),
            plane_z=f32([p[0][2] for p in planes], 0),
            plane_half=f32([p[1] for p in planes], 2),
            plane_xy=f32([p[0][:2] for p in planes], 2),
            plane_id=np.array([p[2] for p in planes], np.int32),
            sphere_c=f32([s[0] for s in spheres], 3),
            sphere_r=f32([s[1] for s in spheres], 0),
            sphere_id=np.array([s[2] for s in spheres], np.int32),
            geom_type=np.asarray(m.geom_type, np.int32),
            geom_pos=np.asarray(d.geom_xpos, np.float32),
            geom_mat=np.asarray(d.geom_xmat, np.float32).reshape(-1, 3, 3),
            geom_size=np.asarray(m.geom_size, np.float32),
            geom_rgb=np.asarray(m.geom_rgba[:, :3], np.float32),
            floor_ids=np.array([p[2] for p in planes], np.int32),
        )


def _check_traceable(typ, name, g, xmat, dynamic):
    """Raise if the fused caster cannot trace this geom exactly."""
    hint = "Use renderer='mjx_ray' for this model."
    if dynamic:
        raise ValueError(f"fused caster: geom {g} ({name!r}) moves; only static geoms are supported. {hint}")
    if typ == mujoco.mjtGeom.mjGEOM_BOX and not np.allclose(xmat, np.eye(3), atol=1e-6):
        raise ValueError(
            f"fused caster: box geom {g} ({name!r}) is rotated; only axis-aligned boxes are supported. {hint}"
        )
    if typ == mujoco.mjtGeom.mjGEOM_PLANE and not np.allclose(xmat, np.eye(3), atol=1e-6):
        raise ValueError(f"fused caster: plane geom {g} ({name!r}) is not horizontal. {hint}")
    if typ not in (int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_SPHERE)):
        raise ValueError(
            f"fused caster: geom {g} ({name!r}) has type {mujoco.mjtGeom(typ).name}; supported: "
            f"box, plane, sphere. {hint}"
        )


def cast_fused(scene: Scene, pos, mat, rays_cam):
    """Fused caster for one camera: (depth [P], geom [P]). pos [3], mat [3,3] camera-to-world."""
    dirs = rays_cam @ mat.T  # [P, 3] world directions, camera-forward component 1
    tiny = 1e-12
    inv = 1.0 / jnp.where(jnp.abs(dirs) < tiny, tiny, dirs)
    # Everything below is elementwise on per-axis [P] arrays, with every geom unrolled: XLA fuses
    # it into one kernel that keeps (best, gid) in registers. (Reductions over a size-3 axis or a
    # [P, B] layout would split it into a kernel and a round trip through memory per box.)
    (dx, dy, dz), (ix, iy, iz) = dirs.T, inv.T
    px, py, pz = pos[0], pos[1], pos[2]
    best = jnp.full(dx.shape, jnp.inf, jnp.float32)
    gid = jnp.full(dx.shape, -1, jnp.int32)

    def keep(ok, t, g, best, gid):
        better = ok & (t < best)
        return jnp.where(better, t, best), jnp.where(better, jnp.int32(g), gid)

    for lo, hi, g in zip(scene.box_lo, scene.box_hi, scene.box_id):
        ax, bx = (float(lo[0]) - px) * ix, (float(hi[0]) - px) * ix
        ay, by = (float(lo[1]) - py) * iy, (float(hi[1]) - py) * iy
        az, bz = (float(lo[2]) - pz) * iz, (float(hi[2]) - pz) * iz
        t_near = jnp.maximum(jnp.maximum(jnp.minimum(ax, bx), jnp.minimum(ay, by)), jnp.minimum(az, bz))
        t_far = jnp.minimum(jnp.minimum(jnp.maximum(ax, bx), jnp.maximum(ay, by)), jnp.maximum(az, bz))
        best, gid = keep((t_far >= t_near) & (t_near >= 0), t_near, int(g), best, gid)
    for z, half, xy, g in zip(scene.plane_z, scene.plane_half, scene.plane_xy, scene.plane_id):
        t = (float(z) - pz) * iz
        ok = (dz <= -mujoco.mjMINVAL) & (t >= 0)
        if half[0] > 0:  # MuJoCo renders (and ray-casts) a plane only within its size
            ok &= jnp.abs(px + t * dx - float(xy[0])) <= float(half[0])
        if half[1] > 0:
            ok &= jnp.abs(py + t * dy - float(xy[1])) <= float(half[1])
        best, gid = keep(ok, t, int(g), best, gid)
    for c, r, g in zip(scene.sphere_c, scene.sphere_r, scene.sphere_id):
        ox, oy, oz = px - float(c[0]), py - float(c[1]), pz - float(c[2])
        a = dx * dx + dy * dy + dz * dz
        b = dx * ox + dy * oy + dz * oz
        disc = b * b - a * (ox * ox + oy * oy + oz * oz - float(r) * float(r))
        sq = jnp.sqrt(jnp.maximum(disc, 0.0))
        t0, t1 = (-b - sq) / a, (-b + sq) / a
        t = jnp.where(t0 >= 0, t0, t1)
        best, gid = keep((disc >= 0) & (t >= 0), t, int(g), best, gid)
    return jnp.where(jnp.isinf(best), 0.0, best), gid


def cast_mjx(model: mjx.Model, data: mjx.Data, pos, mat, rays_cam, exclude_body: int):
    """Reference caster: ``mjx.ray`` per pixel. (depth [P], geom [P])."""
    dirs = rays_cam @ mat.T
    dist, gid = jax.vmap(lambda v: mjx.ray(model, data, pos, v, bodyexclude=exclude_body))(dirs)
    return jnp.where(gid < 0, 0.0, dist), gid


def _surface(scene: Scene, pos, mat, rays_cam, depth, gid, normal=None):
    """World ray directions, hit points and outward unit normals of every pixel's hit (``normal``
    given: a caster's own, e.g. the column caster's slab faces, instead of the hit point's)."""
    dirs = rays_cam @ mat.T
    q = pos + depth[:, None] * dirs
    if normal is not None:
        return dirs, q, normal
    g = jnp.maximum(gid, 0)
    typ = jnp.asarray(scene.geom_type)[g]
    c = jnp.asarray(scene.geom_pos)[g]
    rot = jnp.asarray(scene.geom_mat)[g]  # [P, 3, 3] geom-to-world
    local = jnp.einsum("pji,pj->pi", rot, q - c) / jnp.maximum(jnp.asarray(scene.geom_size)[g], 1e-6)
    axis = jnp.argmax(jnp.abs(local), -1)  # the box face hit is the one the point lies on
    n_local = jax.nn.one_hot(axis, 3) * jnp.sign(jnp.take_along_axis(local, axis[:, None], -1))
    n_box = jnp.einsum("pij,pj->pi", rot, n_local)
    n_sphere = (q - c) / jnp.maximum(jnp.linalg.norm(q - c, axis=-1, keepdims=True), 1e-6)
    n_plane = rot[:, :, 2]  # a plane's normal is its local z
    normal = jnp.where(
        (typ == int(mujoco.mjtGeom.mjGEOM_BOX))[:, None],
        n_box,
        jnp.where((typ == int(mujoco.mjtGeom.mjGEOM_SPHERE))[:, None], n_sphere, n_plane),
    )
    return dirs, q, normal


def shade(scene: Scene, pos, mat, rays_cam, depth, gid):
    """RGB in [0, 1], [P, 3], from depth and geom id (flat colour, one light, floor checker, fog)."""
    _, q, normal = _surface(scene, pos, mat, rays_cam, depth, gid)
    g = jnp.maximum(gid, 0)
    light = 0.5 + 0.5 * normal @ LIGHT  # every face direction gets its own brightness
    return shade_lit(scene, jnp.asarray(scene.geom_rgb)[g] * light[:, None], q[:, 0], q[:, 1], depth, gid)


def shade_lit(scene: Scene, lit, qx, qy, depth, gid):
    """The rest of ``shade`` from the lit flat colour [P, 3] (geom colour x light) and the hit
    points' x, y [P]: floor checker, fog, sky."""
    floor = jnp.isin(gid, jnp.asarray(scene.floor_ids))
    checker = (jnp.floor(qx) + jnp.floor(qy)) % 2
    rgb = lit * jnp.where(floor & (checker > 0), 0.85, 1.0)[:, None]
    fog = jnp.exp(-depth / FOG_DISTANCE)[:, None]
    rgb = rgb * fog + SKY * (1 - fog)
    return jnp.where((gid >= 0)[:, None], rgb, SKY)


def incidence_cosine(scene: Scene, pos, mat, rays_cam, depth, gid, normal=None):
    """|cos| of the angle between ray and surface normal (for the Kinect grazing-angle dropout);
    ``normal`` [P, 3]: the caster's own outward normals (default: from the hit point and geom)."""
    dirs, _, normal = _surface(scene, pos, mat, rays_cam, depth, gid, normal)
    unit = dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    return jnp.abs(jnp.sum(normal * unit, -1))


def to_gray(rgb):
    """ITU-R 601 luma."""
    return rgb @ jnp.array([0.299, 0.587, 0.114])


def to_uint8(x):
    return jnp.clip(jnp.round(x * 255.0), 0, 255).astype(jnp.uint8)
