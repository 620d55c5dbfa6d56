"""Pinhole cameras read from a MuJoCo model, posed by `mjx.Data`, in pure JAX (jit/vmap friendly).

Conventions (shared by `project`, `ray_directions` and `mjx_envs.render`, so a projected point lands on the
rendered pixel that shows it):

- MuJoCo camera frame: the camera looks along its local -z axis, +x is image right, +y is image up.
  `cam_xmat` columns are those axes in world coordinates.
- Image coordinates (u, v): u grows to the right (column), v grows downwards (row). Integer (u, v) is the
  *centre* of pixel column u, row v (OpenCV's convention, as in `sketcher_jax.sketch`); the image covers
  u in [-0.5, width - 0.5], v in [-0.5, height - 0.5]. `round(uv)` gives the pixel index.
- Intrinsics: fy = (height / 2) / tan(fovy / 2) with MuJoCo's vertical `fovy` spanning the full image height
  (as MuJoCo's own renderer does); square pixels, fx = fy; principal point cx = (width - 1) / 2,
  cy = (height - 1) / 2.
- Projection of a camera-frame point (X, Y, Z), forward depth z = -Z:
  u = cx + fx * X / z,  v = cy - fy * Y / z.
- Depth is the distance along the camera's forward axis (-z), not the Euclidean ray length.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Camera:
    """Intrinsics + world pose of one pinhole camera; a pytree whose array leaves may carry batch axes.

    pos: f32[..., 3] camera origin in world; mat: f32[..., 3, 3] camera-to-world rotation (columns = camera
    x, y, z axes in world). width/height are static (part of the treedef), so they never get traced.
    """

    fx: jax.Array  # f32[] focal length in pixels (horizontal)
    fy: jax.Array  # f32[] focal length in pixels (vertical)
    cx: jax.Array  # f32[] principal point column, (width - 1) / 2
    cy: jax.Array  # f32[] principal point row, (height - 1) / 2
    pos: jax.Array  # f32[..., 3]
    mat: jax.Array  # f32[..., 3, 3]
    width: int = dataclasses.field(default=224, metadata=dict(static=True))
    height: int = dataclasses.field(default=224, metadata=dict(static=True))


def camera_id(model: Any, name: str | int) -> int:
    """Camera index by name (or pass an int through); works for `mujoco.MjModel` and `mjx.Model`."""
    if isinstance(name, int | np.integer):
        return int(name)
    if isinstance(model, mujoco.MjModel):
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    else:  # mjx.Model: look the name up in the packed, NUL-separated names buffer.
        names = bytes(np.asarray(model.names))
        cid = -1
        for i, adr in enumerate(np.asarray(model.name_camadr)):
            if names[int(adr) :].split(b"\0", 1)[0].decode() == name:
                cid = i
                break
    if cid < 0:
        raise ValueError(f"camera {name!r} not found in model")
    return int(cid)


def intrinsics(fovy_deg: float, width: int, height: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels for a vertical field of view `fovy_deg` spanning the full image height."""
    fy = (height / 2.0) / math.tan(math.radians(float(fovy_deg)) / 2.0)
    return fy, fy, (width - 1) / 2.0, (height - 1) / 2.0


def camera_from_data(model: Any, data: Any, name: str | int, width: int = 224, height: int = 224) -> Camera:
    """The named camera with its intrinsics from `model` (static) and its world pose from `data`.

    model: `mujoco.MjModel` or `mjx.Model` (only fovy is read; cameras with sensorsize/focal intrinsics
    are not supported). data: `mjx.Data` (cam_xmat [ncam, 3, 3]) or `mujoco.MjData` (cam_xmat [ncam, 9]),
    after kinematics (mjx.forward / mjx.step). Pure: under vmap over data, pos/mat get a batch axis.
    """
    cid = camera_id(model, name)
    sensor = np.asarray(model.cam_sensorsize)[cid]
    if np.any(sensor > 0):
        raise NotImplementedError("cameras with sensorsize/focal intrinsics are not supported; use fovy")
    fx, fy, cx, cy = intrinsics(float(np.asarray(model.cam_fovy)[cid]), width, height)
    pos = jnp.asarray(data.cam_xpos, jnp.float32)[cid]
    mat = jnp.asarray(data.cam_xmat, jnp.float32)[cid].reshape(3, 3)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Camera(f32(fx), f32(fy), f32(cx), f32(cy), pos, mat, width=width, height=height)


def world_to_camera(points: jax.Array, camera: Camera) -> jax.Array:
    """f32[..., 3] world points -> f32[..., 3] camera-frame points (x right, y up, looking along -z)."""
    return (points - camera.pos) @ camera.mat  # row-vector form of mat.T @ (p - pos)


def project(points: jax.Array, camera: Camera) -> tuple[jax.Array, jax.Array]:
    """World points f32[..., 3] -> (uv f32[..., 2] pixel coords, depth f32[...] along the forward axis).

    Points with depth <= 0 are behind the camera and their uv is meaningless (check depth).
    """
    pc = world_to_camera(jnp.asarray(points, jnp.float32), camera)
    depth = -pc[..., 2]
    safe = jnp.where(jnp.abs(depth) < 1e-9, 1e-9, depth)
    u = camera.cx + camera.fx * pc[..., 0] / safe
    v = camera.cy - camera.fy * pc[..., 1] / safe
    return jnp.stack([u, v], axis=-1), depth


def pixel_rays(uv: jax.Array, camera: Camera) -> jax.Array:
    """World-space ray directions f32[..., 3] through pixel coords uv f32[..., 2] (batch axes matching or
    broadcasting against the camera's), scaled to unit *forward* length: mat @ ((u - cx) / fx,
    -(v - cy) / fy, -1), not normalised, so a hit at ray parameter t has forward depth exactly t."""
    uv = jnp.asarray(uv, jnp.float32)
    x, y = (uv[..., 0] - camera.cx) / camera.fx, -(uv[..., 1] - camera.cy) / camera.fy
    return jnp.einsum("...ij,...j->...i", camera.mat, jnp.stack([x, y, -jnp.ones_like(x)], axis=-1))


def unproject_to_plane(uv: jax.Array, camera: Camera, z: float | jax.Array) -> jax.Array:
    """Pixel coords f32[..., 2] -> world points f32[..., 3] where their rays meet the plane at height `z`:
    the inverse of `project` for points on that plane, i.e. a sketch point read in table coordinates
    through a calibrated camera. Rays parallel to the plane give non-finite points."""
    d = pixel_rays(uv, camera)
    t = (z - camera.pos[..., 2:3]) / d[..., 2:3]
    return camera.pos + t * d


def ray_directions(camera: Camera) -> jax.Array:
    """f32[H, W, 3] `pixel_rays` through every pixel centre: the renderer relies on their unit forward
    length (t is depth), and project(pos + t * dir[v, u]) == (u, v)."""
    v, u = jnp.mgrid[0 : camera.height, 0 : camera.width].astype(jnp.float32)
    return pixel_rays(jnp.stack([u, v], axis=-1), camera)


def box_corners(center: jax.Array, half_size: jax.Array, rotation: jax.Array) -> jax.Array:
    """The 8 corners f32[..., 8, 3] of boxes with centre [..., 3], half sizes [..., 3], rotation [..., 3, 3]
    (columns = box axes in world, like geom_xmat)."""
    signs = jnp.array(
        [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=jnp.float32
    )  # [8, 3]
    local = signs * jnp.asarray(half_size, jnp.float32)[..., None, :]  # [..., 8, 3]
    rot = jnp.asarray(rotation, jnp.float32).reshape(*jnp.shape(rotation)[:-2], 3, 3)
    return jnp.asarray(center, jnp.float32)[..., None, :] + local @ jnp.swapaxes(rot, -1, -2)


def project_box(
    center: jax.Array, half_size: jax.Array, rotation: jax.Array, camera: Camera, clip: bool = False
) -> jax.Array:
    """Image bounding box f32[..., 4] = (x1, y1, x2, y2) of the 8 projected corners of an oriented box.

    Used for ground-truth sketch boxes. Assumes the box is in front of the camera. With clip=True the box is
    clipped to the pixel-centre range [0, width - 1] x [0, height - 1].
    """
    uv, _ = project(box_corners(center, half_size, rotation), camera)  # [..., 8, 2]
    lo, hi = uv.min(axis=-2), uv.max(axis=-2)
    box = jnp.concatenate([lo, hi], axis=-1)
    if clip:
        lim = jnp.array([camera.width - 1, camera.height - 1] * 2, jnp.float32)
        box = jnp.clip(box, 0.0, lim)
    return box
