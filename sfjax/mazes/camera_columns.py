"""The column caster: the fused caster's answer, with the box work done once per image column.

Our worlds are 2.5-D: every box is axis-aligned and vertical-sided, and the camera is level (its
up axis is world z; the robot only slides in x, y and turns about z). So every pixel of one image
column has the same horizontal ray direction ``(dx, dy)``; the rows differ only in ``dz``. With
each pixel's ray ``forward + u right + v up`` (forward component 1, as ``camera.pixel_rays``),
column ``c`` has ``(dx, dy) = u_c right_xy + forward_xy`` and row ``r`` has ``dz = v_r``, and one
ray parameter ``t`` is the z-depth for every pixel of the column.

The fused caster's slab test of box ``b`` is ``t_near = max(n2, zn)``, ``t_far = min(f2, zf)``,
hit iff ``t_far >= t_near >= 0``, where ``[n2, f2]`` is the horizontal (x, y) slab interval (per
column) and ``[zn, zf]`` the z-slab one (per row). For a box whose z-extent strictly contains
the camera height, ``zn < 0``, so a pixel hits it iff the column's ray enters its footprint
(``f2 >= n2 >= 0``) and ``zf_r >= n2``. All boxes of one z-extent (a *group*: the walls, the
cubes) share ``zf_r``, so only the group's nearest footprint entry in the column can be the
pixel's hit in that group: if the ray has left the z-slab by then, it has for the others too.
So, per camera:

1. per column and group: the nearest footprint entry ``T`` and its box and face, one reduction
   over the group's boxes (``W x B`` slab tests instead of ``H x W x B``);
2. per pixel: one compare per group (``zf_r >= T_c``), the plane and sphere tests of the fused
   caster, and boxes whose z-extent does *not* contain the camera (low boxes seen from above,
   whose tops are visible, or floating ones) as the fused caster's full per-pixel slab test on
   the per-column ``n2, f2``; then one reduction over these few slots.

Ties resolve as in the fused caster (nearest first; between boxes at equal ``t`` the lower geom
id; boxes before planes before spheres), and every ``t`` is computed with the same float
operations on the same operands as there, so geom ids agree and box and plane depths are
bit-identical on CPU; sphere depths may differ in the last bits (XLA contracts multiply-adds
differently in the two programs). Both stages end in a reduction, so XLA materialises their
results instead of fusing (and recomputing) them into every consumer: on XLA:CPU the same stages
written elementwise ran 4x (pixels) and 12x (columns) slower.

The caster also returns each pixel's face code (which slab face it entered, the plane, or a
sphere): ``shade`` takes the light of a face from a table, and ``normals`` gives the normals
``camera.incidence_cosine`` needs, instead of recovering them from the hit point with per-pixel
gathers as ``camera.shade`` does.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sfjax.mazes import camera

TINY = 1e-12  # as cast_fused
INF = np.float32(np.inf)
NO_KEY = np.int32(2**30)
# Face codes (the low 3 bits of a key): the outward normal of the surface hit.
_FACE_NORMALS = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [0, 0, 1], [0, 0, 1]], np.float32
)  # 6: sphere (computed), 7: no hit
SPHERE_CODE, NO_HIT_CODE = 6, 7
HEIGHT_MARGIN = 1e-4  # m: a box whose top or bottom is this close to the lens takes the general path


@dataclasses.dataclass(frozen=True)
class ColumnScene:
    """Static data of the column caster (numpy constants), built by ``from_scene``."""

    scene: camera.Scene
    cam_z: float  # the lens height every pose has (the fast path relies on it)
    u: np.ndarray  # [W] camera-frame x of each column's rays
    v: np.ndarray  # [H] camera-frame y of each row's rays
    groups: tuple  # ((lo_z, hi_z, lo_xy [Bg, 2], hi_xy [Bg, 2], ids [Bg]), ...): lens strictly inside
    slow_lo: np.ndarray  # [Bs, 3] boxes whose z-extent does not contain the lens height
    slow_hi: np.ndarray  # [Bs, 3]
    slow_id: np.ndarray  # [Bs]
    rank_gid: np.ndarray  # geom id of key rank ngeom + j (planes, then spheres; a box's rank is its id)

    @staticmethod
    def from_scene(
        scene: camera.Scene, rays_cam: np.ndarray, height: int, width: int, cam_z: float, cam_up_world: np.ndarray
    ) -> "ColumnScene":
        """``rays_cam``: the env's pixel rays [H*W, 3] (``camera.pixel_rays``); ``cam_up_world``: the
        camera's y axis in world coordinates at every pose (must be +z: a level camera)."""
        hint = "Use renderer='fused' (or 'mjx_ray') for this model."
        up = np.asarray(cam_up_world, np.float64)
        if not np.allclose(up, [0, 0, 1], atol=1e-6):
            raise ValueError(
                f"columns caster: the camera is not level (its up axis is {up.round(6).tolist()}, "
                f"not world +z); image columns then do not share a horizontal ray. {hint}"
            )
        grid = np.asarray(rays_cam, np.float32).reshape(height, width, 3)
        u, v = grid[0, :, 0], grid[:, 0, 1]
        if not (
            np.array_equal(grid[..., 0], np.broadcast_to(u, (height, width)))
            and np.array_equal(grid[..., 1], np.broadcast_to(v[:, None], (height, width)))
            and (grid[..., 2] == -1).all()
        ):
            raise ValueError(f"columns caster: the pixel rays are not a (column u, row v, -1) grid. {hint}")
        groups: dict = {}
        slow = []
        for lo, hi, g in zip(scene.box_lo, scene.box_hi, scene.box_id):
            if lo[2] + HEIGHT_MARGIN < cam_z < hi[2] - HEIGHT_MARGIN:
                groups.setdefault((float(lo[2]), float(hi[2])), []).append((lo, hi, g))
            else:
                slow.append((lo, hi, g))
        ngeom = len(scene.geom_type)
        return ColumnScene(
            scene=scene,
            cam_z=float(cam_z),
            u=u.copy(),
            v=v.copy(),
            groups=tuple(
                (
                    lz,
                    hz,
                    np.array([b[0][:2] for b in bs], np.float32),
                    np.array([b[1][:2] for b in bs], np.float32),
                    np.array([b[2] for b in bs], np.int32),
                )
                for (lz, hz), bs in sorted(groups.items())
            ),
            slow_lo=np.array([b[0] for b in slow], np.float32).reshape(-1, 3),
            slow_hi=np.array([b[1] for b in slow], np.float32).reshape(-1, 3),
            slow_id=np.array([b[2] for b in slow], np.int32),
            rank_gid=np.concatenate([scene.plane_id, scene.sphere_id]).astype(np.int32),
        )._check(ngeom)

    def _check(self, ngeom):
        assert (ngeom + self.rank_gid.size) * 8 < NO_KEY
        return self


def _lexmin(a, b):
    """Smaller (t, key) pair; on equal t the smaller key (lower geom id, boxes before planes)."""
    (ta, ka), (tb, kb) = a, b
    take_a = (ta < tb) | ((ta == tb) & (ka < kb))
    return jnp.where(take_a, ta, tb), jnp.where(take_a, ka, kb)


def _reduce_lexmin(t, key, axis):
    return jax.lax.reduce((t, key), (INF, NO_KEY), _lexmin, (axis,))


def _inv(d):
    return 1.0 / jnp.where(jnp.abs(d) < TINY, TINY, d)


def cast_columns(cs: ColumnScene, pos, mat):
    """Column caster for one camera: (depth [P], geom [P], face code [P]), the same depth and geom
    ids as ``camera.cast_fused(cs.scene, pos, mat, rays)``; the face code (0..5: the outward
    normal +x, -x, +y, -y, +z, -z; 6: a sphere; 7: no hit) is for ``shade`` and ``normals``.
    pos [3] (pos[2] must be ``cs.cam_z``), mat [3, 3] camera-to-world of a level camera."""
    scene = cs.scene
    ngeom = len(scene.geom_type)
    W, H = cs.u.shape[0], cs.v.shape[0]
    # The same world directions as cast_fused's rays_cam @ mat.T: for a level camera the terms
    # dropped here (v * mat[0:2, 1], u * mat[2, 0] - mat[2, 2]) are exact zeros.
    dx, dy, dz = _dirs(cs, mat)
    ix, iy, iz = _inv(dx), _inv(dy), _inv(dz)
    px, py, pz = pos[0], pos[1], pos[2]
    xcode = jnp.where(ix < 0, 0, 1).astype(jnp.int32)  # entering an x face: normal -sign(dx)
    ycode = jnp.where(iy < 0, 2, 3).astype(jnp.int32)
    zcode = jnp.where(iz < 0, 4, 5).astype(jnp.int32)

    def footprint(lo_xy, hi_xy):
        """Horizontal slab interval [n2, f2] of boxes [B] along each column's ray: [W, B] each,
        and the face code of the entry."""
        ax, bx = (lo_xy[:, 0] - px) * ix[:, None], (hi_xy[:, 0] - px) * ix[:, None]
        ay, by = (lo_xy[:, 1] - py) * iy[:, None], (hi_xy[:, 1] - py) * iy[:, None]
        mx, my = jnp.minimum(ax, bx), jnp.minimum(ay, by)
        n2 = jnp.maximum(mx, my)
        f2 = jnp.minimum(jnp.maximum(ax, bx), jnp.maximum(ay, by))
        code = jnp.where(mx >= my, xcode[:, None], ycode[:, None])
        return n2, f2, code

    def zslab(lo_z, hi_z):
        az, bz = (lo_z - pz) * iz, (hi_z - pz) * iz
        return jnp.minimum(az, bz), jnp.maximum(az, bz)  # [H] each

    slots_t, slots_k = [], []  # per-pixel candidates [H, W]
    # 1. fast groups: one reduction per group over its boxes, per column
    for lo_z, hi_z, lo_xy, hi_xy, ids in cs.groups:
        n2, f2, code = footprint(lo_xy, hi_xy)
        ok = (f2 >= n2) & (n2 >= 0)
        t_col, k_col = _reduce_lexmin(jnp.where(ok, n2, INF), jnp.where(ok, ids * 8 + code, NO_KEY), 1)  # [W]
        _, zf = zslab(np.float32(lo_z), np.float32(hi_z))
        hit = zf[:, None] >= t_col[None, :]
        slots_t.append(jnp.where(hit, t_col[None, :], INF))
        slots_k.append(jnp.broadcast_to(k_col[None, :], (H, W)))
    # 2. other boxes: the fused caster's slab test, its x/y part per column
    if cs.slow_id.size:
        n2, f2, code = footprint(cs.slow_lo[:, :2], cs.slow_hi[:, :2])  # [W, Bs]
        for j in range(cs.slow_id.size):
            zn, zf = zslab(cs.slow_lo[j, 2], cs.slow_hi[j, 2])
            t_near = jnp.maximum(n2[None, :, j], zn[:, None])
            t_far = jnp.minimum(f2[None, :, j], zf[:, None])
            ok = (t_far >= t_near) & (t_near >= 0)
            c = jnp.where(zn[:, None] > n2[None, :, j], zcode[:, None], code[None, :, j])
            slots_t.append(jnp.where(ok, t_near, INF))
            slots_k.append(jnp.where(ok, int(cs.slow_id[j]) * 8 + c, NO_KEY))
    # 3. planes and spheres, exactly as cast_fused
    rank = ngeom  # key = rank * 8 + face code; a box's rank is its geom id, planes' and spheres' follow
    for z, half, xy in zip(scene.plane_z, scene.plane_half, scene.plane_xy):
        t = ((float(z) - pz) * iz)[:, None]  # [H, 1]
        ok = (dz[:, None] <= -mujoco.mjMINVAL) & (t >= 0)
        if half[0] > 0:
            ok &= jnp.abs(px + t * dx[None, :] - float(xy[0])) <= float(half[0])
        if half[1] > 0:
            ok &= jnp.abs(py + t * dy[None, :] - float(xy[1])) <= float(half[1])
        ok = jnp.broadcast_to(ok, (H, W))
        slots_t.append(jnp.where(ok, t, INF))
        slots_k.append(jnp.full((H, W), rank * 8 + 4, jnp.int32))  # horizontal plane: normal +z
        rank += 1
    dxw, dyw, dzh = dx[None, :], dy[None, :], dz[:, None]
    for c, r in zip(scene.sphere_c, scene.sphere_r):
        ox, oy, oz = px - float(c[0]), py - float(c[1]), pz - float(c[2])
        a = (dxw * dxw + dyw * dyw) + dzh * dzh
        b = (dxw * ox + dyw * oy) + dzh * oz
        disc = b * b - a * (ox * ox + oy * oy + oz * oz - float(r) * float(r))
        sq = jnp.sqrt(jnp.maximum(disc, 0.0))
        # cast_fused's t = t0 if t0 >= 0 else t1, t0/1 = (-b -/+ sq) / a, with one division (a > 0)
        t = (-b + jnp.where(-b - sq >= 0, -sq, sq)) / a
        ok = (disc >= 0) & (t >= 0)
        slots_t.append(jnp.where(ok, t, INF))
        slots_k.append(jnp.full((H, W), rank * 8 + SPHERE_CODE, jnp.int32))
        rank += 1
    best, key = _reduce_lexmin(jnp.stack(slots_t), jnp.stack(slots_k), 0)  # [H, W]
    best, key = best.reshape(-1), key.reshape(-1)

    miss = jnp.isinf(best)
    depth = jnp.where(miss, 0.0, best)
    r, code = key >> 3, jnp.where(miss, NO_HIT_CODE, key & 7)
    gid = r
    for j, g in enumerate(cs.rank_gid):
        gid = jnp.where(r == ngeom + j, int(g), gid)
    return depth, jnp.where(miss, -1, gid).astype(jnp.int32), code


def _dirs(cs: ColumnScene, mat):
    """World ray directions (dx, dy per column [W], dz per row [H]), as cast_columns has them."""
    W, H = cs.u.shape[0], cs.v.shape[0]
    cols = np.stack([cs.u, np.zeros(W, np.float32), -np.ones(W, np.float32)], -1)
    rows = np.stack([np.zeros(H, np.float32), cs.v, -np.ones(H, np.float32)], -1)
    dcol = cols @ mat.T
    return dcol[:, 0], dcol[:, 1], (rows @ mat.T)[:, 2]


def _hit_points(cs: ColumnScene, pos, mat, depth):
    """x, y, z [P] of each pixel's hit, pos + depth * dir (as camera._surface)."""
    dx, dy, dz = _dirs(cs, mat)
    H, W = cs.v.shape[0], cs.u.shape[0]
    d = depth.reshape(H, W)
    return (
        (pos[0] + d * dx[None, :]).reshape(-1),
        (pos[1] + d * dy[None, :]).reshape(-1),
        (pos[2] + d * dz[:, None]).reshape(-1),
    )


def _sphere_normal(cs: ColumnScene, q, gid):
    """Outward unit normal [3, P] of the sphere each pixel hit (as camera._surface)."""
    cx, cy, cz = (float(x) for x in cs.scene.sphere_c[0])  # (off spheres the result is not used)
    for c, g in zip(cs.scene.sphere_c[1:], cs.scene.sphere_id[1:]):
        on = gid == int(g)
        cx, cy, cz = (jnp.where(on, float(c[0]), cx), jnp.where(on, float(c[1]), cy), jnp.where(on, float(c[2]), cz))
    ox, oy, oz = q[0] - cx, q[1] - cy, q[2] - cz
    norm = jnp.maximum(jnp.sqrt(ox * ox + oy * oy + oz * oz), 1e-6)
    return jnp.stack([ox, oy, oz]) / norm  # one division op: XLA:CPU fuses it (three would not)


def normals(cs: ColumnScene, pos, mat, depth, gid, code):
    """Outward unit normals [P, 3] of the hits of ``cast_columns`` (no hit: +z), e.g. for
    ``camera.incidence_cosine``."""
    n = jnp.asarray(_FACE_NORMALS)[code]
    if cs.scene.sphere_id.size:
        ns = _sphere_normal(cs, _hit_points(cs, pos, mat, depth), gid).T
        n = jnp.where((code == SPHERE_CODE)[:, None], ns, n)
    return n


def shade(cs: ColumnScene, pos, mat, depth, gid, code):
    """RGB in [0, 1], [P, 3], as ``camera.shade`` from the hits of ``cast_columns``. The light of a
    box or plane face depends only on its face code: one table look-up per pixel instead of a
    normal and its dot product."""
    scene = cs.scene
    face_light = (0.5 + 0.5 * _FACE_NORMALS @ camera.LIGHT).astype(np.float32)  # [8]
    table = (scene.geom_rgb[:, None, :] * face_light[None, :, None]).reshape(-1, 3)  # [ngeom * 8, 3]
    g = jnp.maximum(gid, 0)
    lit = jnp.asarray(table)[g * 8 + code]
    q = _hit_points(cs, pos, mat, depth)
    if scene.sphere_id.size:
        nx, ny, nz = _sphere_normal(cs, q, gid)
        light = 0.5 + 0.5 * (nx * camera.LIGHT[0] + ny * camera.LIGHT[1] + nz * camera.LIGHT[2])
        rgb = scene.geom_rgb[scene.sphere_id[0]]
        for sg in scene.sphere_id[1:]:
            rgb = jnp.where((gid == int(sg))[:, None], scene.geom_rgb[sg], rgb)
        lit = jnp.where((code == SPHERE_CODE)[:, None], rgb * light[:, None], lit)
    return camera.shade_lit(scene, lit, q[0], q[1], depth, gid)
