"""Pure-JAX ray caster for MJX scenes: rgb / depth / segmentation per camera, jit- and vmap-friendly.

Why: rendering on the accelerator next to `mjx.step` keeps whole rollouts (physics + pixels) inside one
jitted, vmapped program. Instead of vmapping `mjx.ray` per pixel we intersect all rays with all visible geoms
of one type at once (static grouping by type, no branching), reduce to the nearest hit per type, then per
ray; shading is Lambert diffuse + ambient with MuJoCo's lights and headlight, plus an optional hard shadow
(one more intersection pass toward the first shadow-casting light).

Supported geoms: plane (one-sided, like MuJoCo: visible from +z; size 0 = infinite), sphere, capsule,
ellipsoid, box. Cylinders, meshes, height fields and SDFs are skipped (with a warning at construction).
Only poses come from `data` (geom_xpos / geom_xmat / cam_xpos / cam_xmat); types, sizes, colours, camera
intrinsics and lights are read once from the `mujoco.MjModel` (lights at the model's initial pose).

Per-call cost, per camera: H*W primary rays x G visible geoms analytic intersections (+ the same again with
shadows on), then O(H*W) shading. Peak memory per camera ~ H*W*G_type*4 bytes per intermediate when XLA does
not fuse the per-type pass; all maths is fp32. Pixel convention: see `mjx_envs.camera` (integer uv =
pixel centre, depth = distance along the camera's forward axis).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_envs.camera import Camera, camera_id, intrinsics, ray_directions

_G = mujoco.mjtGeom
SUPPORTED = (int(_G.mjGEOM_PLANE), int(_G.mjGEOM_SPHERE), int(_G.mjGEOM_CAPSULE), int(_G.mjGEOM_ELLIPSOID))
SUPPORTED += (int(_G.mjGEOM_BOX),)
_EPS = 1e-5  # smallest accepted ray parameter
_BIG = 1e12
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)  # MuJoCo's internal default geom rgba


# ----------------------------------------------------------------------------------------------------------
# Ray-primitive intersections in the geom's local frame. Components are passed as separate arrays (x, y, z),
# each broadcastable to [N, Gt] (rays x geoms of one type), so every op is elementwise and fuses.
# Each returns the ray parameter t of the first hit with t > _EPS, or +inf.


def _quad(a, b, c):
    """Smallest root t > _EPS of a t^2 + 2 b t + c = 0 (inf if none)."""
    disc = b * b - a * c
    ok = (disc >= 0) & (a > 1e-12)
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    inv_a = 1.0 / jnp.where(a > 1e-12, a, 1.0)
    t0 = (-b - sq) * inv_a
    t1 = (-b + sq) * inv_a
    t = jnp.where(t0 > _EPS, t0, jnp.where(t1 > _EPS, t1, jnp.inf))
    return jnp.where(ok, t, jnp.inf)


def _hit_plane(o, d, size):
    ox, oy, oz = o
    dx, dy, dz = d
    t = -oz / jnp.where(dz < -1e-12, dz, -1.0)
    px, py = ox + t * dx, oy + t * dy
    inside = ((size[0] <= 0) | (jnp.abs(px) <= size[0])) & ((size[1] <= 0) | (jnp.abs(py) <= size[1]))
    return jnp.where((dz < -1e-12) & (t > _EPS) & inside, t, jnp.inf)


def _hit_sphere(o, d, size):
    ox, oy, oz = o
    dx, dy, dz = d
    r = size[0]
    return _quad(
        dx * dx + dy * dy + dz * dz, ox * dx + oy * dy + oz * dz, ox * ox + oy * oy + oz * oz - r * r
    )


def _hit_ellipsoid(o, d, size):
    o = tuple(oi / si for oi, si in zip(o, size))
    d = tuple(di / si for di, si in zip(d, size))
    return _hit_sphere(o, d, (1.0,))


def _hit_box(o, d, size):
    tn, tf = -jnp.inf, jnp.inf
    for oi, di, si in zip(o, d, size):
        inv = 1.0 / jnp.where(jnp.abs(di) < 1e-12, jnp.where(di < 0, -1e-12, 1e-12), di)
        t1, t2 = (-si - oi) * inv, (si - oi) * inv
        tn = jnp.maximum(tn, jnp.minimum(t1, t2))
        tf = jnp.minimum(tf, jnp.maximum(t1, t2))
    t = jnp.where(tn > _EPS, tn, tf)
    return jnp.where((tn <= tf) & (tf > _EPS), t, jnp.inf)


def _hit_capsule(o, d, size):
    # A capsule is the union of a finite cylinder's round side and two end spheres; the first hit of a union
    # is the min of the components' first hits (the flat cylinder ends lie inside the spheres).
    ox, oy, oz = o
    dx, dy, dz = d
    r, h = size[0], size[1]
    t_side = _quad(dx * dx + dy * dy, ox * dx + oy * dy, ox * ox + oy * oy - r * r)
    t_side = jnp.where(jnp.abs(oz + t_side * dz) <= h, t_side, jnp.inf)
    a = dx * dx + dy * dy + dz * dz
    bxy, cxy = ox * dx + oy * dy, ox * ox + oy * oy - r * r
    t_top = _quad(a, bxy + (oz - h) * dz, cxy + (oz - h) ** 2)
    t_bot = _quad(a, bxy + (oz + h) * dz, cxy + (oz + h) ** 2)
    return jnp.minimum(t_side, jnp.minimum(t_top, t_bot))


_HIT = {
    int(_G.mjGEOM_PLANE): _hit_plane,
    int(_G.mjGEOM_SPHERE): _hit_sphere,
    int(_G.mjGEOM_CAPSULE): _hit_capsule,
    int(_G.mjGEOM_ELLIPSOID): _hit_ellipsoid,
    int(_G.mjGEOM_BOX): _hit_box,
}


def _argmin_min(t):
    """(argmin, min) over the last axis of t [N, Gt] in one variadic reduction (one pass over t)."""
    idx = jax.lax.broadcasted_iota(jnp.int32, t.shape, 1)

    def pick(a, b):
        (ta, ia), (tb, ib) = a, b
        take_b = (tb < ta) | ((tb == ta) & (ib < ia))
        return jnp.where(take_b, tb, ta), jnp.where(take_b, ib, ia)

    tk, k = jax.lax.reduce((t, idx), (jnp.float32(jnp.inf), jnp.int32(0)), pick, (1,))
    return k, tk


def _to_local(v, pos, mat):
    """Components of R^T (v - pos): v [..., 3], pos [Gt, 3] (None: 0), mat [Gt, 3, 3] -> 3 x [..., Gt]."""
    rel = [v[..., None, j] - pos[:, j] if pos is not None else v[..., None, j] for j in range(3)]
    return tuple(rel[0] * mat[:, 0, k] + rel[1] * mat[:, 1, k] + rel[2] * mat[:, 2, k] for k in range(3))


# ----------------------------------------------------------------------------------------------------------


class Renderer:
    """Ray-casting renderer for a fixed `mujoco.MjModel`; `render(data)` is pure (jit it, vmap it).

    Args:
      mj_model: the scene (static info is read once from it).
      cameras: camera names (or ids) to render; output dict keys are the given names (str()).
      width, height: image size in pixels (all cameras).
      shadows: cast a shadow ray toward the first light with castshadow (doubles intersection cost).
      geomgroups: geom groups to draw (MuJoCo's viewer default is 0, 1, 2); transparent geoms (alpha 0)
        are never drawn.
      background: rgb in [0, 1] of pixels that hit nothing.
      far: depth of pixels that hit nothing.
    """

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        cameras: Sequence[str | int] = ("ego", "wrist"),
        width: int = 224,
        height: int = 224,
        shadows: bool = True,
        geomgroups: Sequence[int] = (0, 1, 2),
        background: Sequence[float] = (0.32, 0.38, 0.45),
        far: float = float("inf"),
    ):
        m = mj_model
        self.width, self.height, self.shadows, self.far = int(width), int(height), bool(shadows), float(far)
        self.names = tuple(str(c) for c in cameras)
        self.cam_ids = tuple(camera_id(m, c) for c in cameras)
        self.intrinsics = {}
        for name, cid in zip(self.names, self.cam_ids):
            if np.any(m.cam_sensorsize[cid] > 0):
                raise NotImplementedError(f"camera {name!r}: sensorsize/focal intrinsics are not supported")
            self.intrinsics[name] = intrinsics(float(m.cam_fovy[cid]), self.width, self.height)

        # Static per-geom info.
        gtype = np.asarray(m.geom_type, np.int64)
        rgba = np.asarray(m.geom_rgba, np.float32).copy()
        matid = np.asarray(m.geom_matid)
        use_mat = (matid >= 0) & np.all(rgba == _DEFAULT_RGBA, axis=1)  # geom rgba overrides unless default
        rgba[use_mat] = np.asarray(m.mat_rgba, np.float32)[matid[use_mat]]
        self.geom_rgb = rgba[:, :3]  # [ngeom, 3]
        self.geom_size = np.asarray(m.geom_size, np.float32)  # [ngeom, 3]
        visible = np.isin(np.asarray(m.geom_group), np.asarray(list(geomgroups))) & (rgba[:, 3] > 0)
        skipped = sorted({mujoco.mjtGeom(t).name for t in gtype[visible] if int(t) not in SUPPORTED})
        if skipped:
            warnings.warn(f"Renderer skips unsupported geom types: {skipped}", stacklevel=2)
        self.groups = {t: np.nonzero(visible & (gtype == t))[0] for t in SUPPORTED}
        self.groups = {t: ids for t, ids in self.groups.items() if ids.size}
        self.geom_type = gtype

        # Lights at the model's initial pose (mjx.Data carries no light poses).
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        active = np.asarray(m.light_active, bool)
        directional = np.asarray(m.light_type) == int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
        self.lights = [
            dict(
                directional=bool(directional[i]),
                pos=np.asarray(d.light_xpos[i], np.float32),
                dir=np.asarray(d.light_xdir[i], np.float32),
                diffuse=np.asarray(m.light_diffuse[i], np.float32),
                castshadow=bool(m.light_castshadow[i]),
            )
            for i in range(m.nlight)
            if active[i]
        ]
        ambient = np.asarray(m.light_ambient, np.float32)[active].sum(0) if m.nlight else np.zeros(3)
        if not self.lights:  # fixed key light from above-front-left so unlit scenes still show shape
            key = np.array([0.3, 0.4, -1.0], np.float32)
            self.lights = [
                dict(directional=True, pos=np.zeros(3, np.float32), dir=key / np.linalg.norm(key),
                     diffuse=np.full(3, 0.7, np.float32), castshadow=True)
            ]  # fmt: skip
        hl = m.vis.headlight
        self.headlight_diffuse = np.asarray(hl.diffuse, np.float32) * (hl.active != 0)
        self.ambient = np.asarray(ambient, np.float32) + np.asarray(hl.ambient, np.float32) * (hl.active != 0)
        self.background = np.asarray(background, np.float32)
        self.shadow_light = next((i for i, lt in enumerate(self.lights) if lt["castshadow"]), None)

    # ---- geometry --------------------------------------------------------------------------------------

    def intersect(self, origins: jax.Array, dirs: jax.Array, geom_xpos: jax.Array, geom_xmat: jax.Array):
        """Nearest hit of rays origins [N|1, 3] + t * dirs [N|1, 3] (a shared origin / direction is cheaper).

        Returns (t f32[N], inf on miss; geom id i32[N], -1 on miss); t is in units of |dirs|.
        """
        n = max(origins.shape[0], dirs.shape[0])
        best_t = jnp.full((n,), jnp.inf, jnp.float32)
        best_g = jnp.full((n,), -1, jnp.int32)
        for t_id, ids in self.groups.items():
            pos, mat = geom_xpos[ids], geom_xmat[ids]
            o = _to_local(origins, pos, mat)  # 3 x [N|1, Gt]
            d = _to_local(dirs, None, mat)  # 3 x [N|1, Gt]
            size = tuple(jnp.asarray(self.geom_size[ids, k]) for k in range(3))
            t = _HIT[t_id](o, d, size)  # [N, Gt]
            k, tk = _argmin_min(t)
            closer = tk < best_t
            best_t = jnp.where(closer, tk, best_t)
            best_g = jnp.where(closer, jnp.asarray(ids, jnp.int32)[k], best_g)
        # Materialise: otherwise XLA may fuse (= recompute) the whole [N, G] pass into every consumer.
        return jax.lax.optimization_barrier((best_t, best_g))

    def _normals(self, points, gid, geom_xpos, geom_xmat):
        """World unit normals f32[N, 3] at surface points [N, 3] of geoms gid [N] (>= 0)."""
        pos, mat = geom_xpos[gid], geom_xmat[gid]  # [N, 3], [N, 3, 3]
        rel = points - pos
        p = jnp.stack([sum(rel[:, j] * mat[:, j, k] for j in range(3)) for k in range(3)], axis=1)
        size = jnp.asarray(self.geom_size)[gid]
        gtype = jnp.asarray(self.geom_type, jnp.int32)[gid]
        ez = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], jnp.float32), p.shape)
        rel = jnp.abs(p) / jnp.maximum(size, 1e-9)
        axis = jnp.argmax(rel, axis=1)
        n_box = jax.nn.one_hot(axis, 3, dtype=jnp.float32) * jnp.sign(p)
        n_ell = p / jnp.maximum(size * size, 1e-12)
        n_cap = p - ez * jnp.clip(p[:, 2:3], -size[:, 1:2], size[:, 1:2])
        n_loc = jnp.select(
            [
                (gtype == int(_G.mjGEOM_PLANE))[:, None],
                (gtype == int(_G.mjGEOM_BOX))[:, None],
                (gtype == int(_G.mjGEOM_ELLIPSOID))[:, None],
                (gtype == int(_G.mjGEOM_CAPSULE))[:, None],
            ],
            [ez, n_box, n_ell, n_cap],
            p,  # sphere
        )
        n = jnp.stack([sum(mat[:, j, k] * n_loc[:, k] for k in range(3)) for j in range(3)], axis=1)
        return n / jnp.maximum(jnp.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    # ---- cameras / rendering ---------------------------------------------------------------------------

    def camera(self, data: Any, name: str) -> Camera:
        """The named camera posed by `data` (same intrinsics the renderer uses)."""
        cid = self.cam_ids[self.names.index(name)]
        fx, fy, cx, cy = (jnp.float32(x) for x in self.intrinsics[name])
        pos = jnp.asarray(data.cam_xpos, jnp.float32)[cid]
        mat = jnp.asarray(data.cam_xmat, jnp.float32)[cid].reshape(3, 3)
        return Camera(fx, fy, cx, cy, pos, mat, width=self.width, height=self.height)

    def render_camera(self, data: Any, cam: Camera) -> dict[str, jax.Array]:
        """{"rgb": u8[H, W, 3], "depth": f32[H, W] (forward-axis distance, `far` on miss),
        "segmentation": i32[H, W] (geom id, -1 on miss)} for one camera and one (unbatched) data."""
        h, w = cam.height, cam.width
        xpos = jnp.asarray(data.geom_xpos, jnp.float32)
        xmat = jnp.asarray(data.geom_xmat, jnp.float32).reshape(-1, 3, 3)
        dirs = ray_directions(cam).reshape(h * w, 3)  # forward component 1 => t is depth
        t, gid = self.intersect(cam.pos[None], dirs, xpos, xmat)
        hit = gid >= 0
        g = jnp.maximum(gid, 0)
        pts = cam.pos + jnp.where(hit, t, 0.0)[:, None] * dirs
        n = self._normals(pts, g, xpos, xmat)
        view = -dirs / jnp.linalg.norm(dirs, axis=1, keepdims=True)
        n = jnp.where(jnp.sum(n * view, axis=1, keepdims=True) < 0, -n, n)  # face the viewer
        light = jnp.broadcast_to(jnp.asarray(self.ambient), (h * w, 3))
        light = light + jnp.asarray(self.headlight_diffuse) * jnp.maximum(
            jnp.sum(n * view, 1, keepdims=True), 0
        )
        for i, lt in enumerate(self.lights):
            if lt["directional"]:
                to_l = -jnp.asarray(lt["dir"])[None]  # [1, 3], shared by all rays
                dist_l = jnp.full((h * w,), jnp.inf)
            else:
                delta = jnp.asarray(lt["pos"]) - pts
                dist_l = jnp.linalg.norm(delta, axis=1)
                to_l = delta / jnp.maximum(dist_l, 1e-9)[:, None]
            lam = jnp.maximum(jnp.sum(n * to_l, axis=1), 0.0)
            if self.shadows and i == self.shadow_light:
                # barrier: keep the gathers behind the origins out of the fused ray x geom pass
                origins = jax.lax.optimization_barrier(pts + 1e-3 * n)
                ts, _ = self.intersect(origins, to_l, xpos, xmat)
                lam = jnp.where(ts < dist_l, 0.0, lam)
            light = light + jnp.asarray(lt["diffuse"]) * lam[:, None]
        base = jnp.asarray(self.geom_rgb)[g]
        rgb = jnp.where(hit[:, None], jnp.clip(base * light, 0.0, 1.0), jnp.asarray(self.background))
        return {
            "rgb": jnp.round(rgb * 255.0).astype(jnp.uint8).reshape(h, w, 3),
            "depth": jnp.where(hit, t, self.far).astype(jnp.float32).reshape(h, w),
            "segmentation": gid.reshape(h, w),
        }

    def render(self, data: Any) -> dict[str, dict[str, jax.Array]]:
        """Render every configured camera for one (unbatched) `mjx.Data`: {camera name: render_camera(...)}.

        Pure; use `jax.jit(jax.vmap(renderer.render))` for a batch (or `render_batch`).
        """
        return {name: self.render_camera(data, self.camera(data, name)) for name in self.names}

    def render_batch(self, data: Any) -> dict[str, dict[str, jax.Array]]:
        """`render` vmapped over the leading axis of a batched `mjx.Data` (jit the caller, or use as is)."""
        return jax.vmap(self.render)(data)
