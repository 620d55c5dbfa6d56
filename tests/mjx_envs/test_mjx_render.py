"""Camera convention + ray-cast renderer on the fallback tabletop scene (CPU, small images, few compiles)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_envs.bench import batched_data, fallback_model
from mjx_envs.camera import (
    Camera,
    camera_from_data,
    intrinsics,
    project,
    project_box,
    ray_directions,
    unproject_to_plane,
)
from mjx_envs.render import Renderer

W = H = 64
ODD = 63  # odd size: the centre pixel's ray is exactly the optical axis


@pytest.fixture(scope="module")
def scene():
    m = fallback_model()
    mx = mjx.put_model(m)
    datas = batched_data(m, 3, seed=1)
    r = Renderer(m, cameras=("ego", "wrist"), width=W, height=H)
    batch = jax.jit(jax.vmap(r.render))(datas)
    return dict(m=m, mx=mx, datas=datas, r=r, batch=batch)


@pytest.fixture(scope="module")
def render_cam(scene):
    return jax.jit(scene["r"].render_camera)


def _data(scene, i=0):
    return jax.tree.map(lambda x: x[i], scene["datas"])


def _gid(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)


def _look_at(eye, target, size=ODD, fovy=40.0):
    """A Camera at eye looking at target (camera -z toward target, +y roughly world +z)."""
    eye, target = np.asarray(eye, np.float32), np.asarray(target, np.float32)
    back = eye - target
    back /= np.linalg.norm(back)
    up = np.array([0, 0, 1.0]) if abs(back[2]) < 0.99 else np.array([0, 1.0, 0])
    x = np.cross(up, back)
    x /= np.linalg.norm(x)
    y = np.cross(back, x)
    fx, fy, cx, cy = (jnp.float32(v) for v in intrinsics(fovy, size, size))
    mat = jnp.asarray(np.stack([x, y, back], axis=1), jnp.float32)
    return Camera(fx, fy, cx, cy, jnp.asarray(eye), mat, width=size, height=size)


def test_camera_from_data_matches_renderer(scene):
    d = _data(scene)
    cam = camera_from_data(scene["m"], d, "ego", W, H)
    cam2 = camera_from_data(scene["mx"], d, "ego", W, H)  # mjx.Model name lookup
    ref = scene["r"].camera(d, "ego")
    for a, b in [(cam, ref), (cam2, ref)]:
        np.testing.assert_allclose(a.pos, b.pos)
        np.testing.assert_allclose(a.mat, b.mat)
        assert float(a.fy) == pytest.approx(float(b.fy)) and a.width == W
    # fovy spans the full height: the top edge of the image (v = -0.5) is at fovy / 2 above the axis.
    fovy = float(scene["m"].cam_fovy[mujoco.mj_name2id(scene["m"], mujoco.mjtObj.mjOBJ_CAMERA, "ego")])
    assert (H / 2) / float(cam.fy) == pytest.approx(np.tan(np.radians(fovy) / 2), rel=1e-6)
    with pytest.raises(ValueError, match="nope"):
        camera_from_data(scene["m"], d, "nope")


def test_projected_object_centres_hit_their_geoms(scene):
    m, r = scene["m"], scene["r"]
    for i in range(3):
        d = _data(scene, i)
        seg = np.asarray(scene["batch"]["ego"]["segmentation"][i])
        cam = r.camera(d, "ego")
        for name in ("red_box", "green_ball", "blue_capsule", "yellow_ellipsoid"):
            g = _gid(m, name)
            uv, depth = project(d.geom_xpos[g], cam)
            assert float(depth) > 0
            u, v = np.round(np.asarray(uv)).astype(int)
            assert seg[v, u] == g, (name, i)


def test_unproject_to_plane_inverts_project(scene):
    """Points on a plane project to pixels that unproject back onto the same points, one camera or a batch."""
    cam = scene["r"].camera(_data(scene), "ego")
    pts = jnp.asarray([[0.1, -0.2, 0.02], [-0.15, 0.1, 0.02], [0.0, 0.0, 0.02]])
    uv, _ = project(pts, cam)
    np.testing.assert_allclose(np.asarray(unproject_to_plane(uv, cam, 0.02)), np.asarray(pts), atol=1e-4)
    cams = jax.vmap(lambda d: scene["r"].camera(d, "ego"))(scene["datas"])
    uvb, _ = jax.vmap(project)(pts, cams)
    back = unproject_to_plane(uvb, cams, 0.02)
    np.testing.assert_allclose(np.asarray(back), np.asarray(pts), atol=1e-4)


def test_depth_unprojects_to_pixel_centres(scene):
    """pos + depth * ray_dir projects back onto the same pixel: renderer and project share one convention."""
    d = _data(scene)
    out = scene["batch"]["ego"]
    depth = np.asarray(out["depth"][0])
    cam = scene["r"].camera(d, "ego")
    pts = cam.pos + depth[..., None] * ray_directions(cam)
    uv, z = project(pts, cam)
    vv, uu = np.mgrid[0:H, 0:W]
    np.testing.assert_allclose(np.asarray(uv), np.stack([uu, vv], -1), atol=2e-3)
    np.testing.assert_allclose(np.asarray(z), depth, rtol=1e-5)


def test_sphere_depth_on_axis_and_background(scene, render_cam):
    m, d = scene["m"], _data(scene)
    g = _gid(m, "green_ball")
    c = np.asarray(d.geom_xpos[g])
    radius = float(m.geom_size[g, 0])
    eye = c + np.array([0.3, -0.4, 0.5])
    out = render_cam(d, _look_at(eye, c))
    k = ODD // 2
    assert int(out["segmentation"][k, k]) == g
    assert float(out["depth"][k, k]) == pytest.approx(np.linalg.norm(eye - c) - radius, abs=1e-5)
    # Looking up from above everything: background everywhere.
    up = render_cam(d, _look_at([0, 0, 3.0], [0.01, 0.0, 10.0]))
    assert np.all(np.asarray(up["segmentation"]) == -1)
    assert np.all(np.isinf(np.asarray(up["depth"])))
    bg = np.round(np.asarray(scene["r"].background) * 255).astype(np.uint8)
    assert np.all(np.asarray(up["rgb"]) == bg)


def test_intersection_matches_mjx_ray(scene):
    """Nearest hit (distance, geom) of random rays vs mjx.ray: plane, box, sphere, capsule, ellipsoid."""
    m, mx, d, r = scene["m"], scene["mx"], _data(scene), scene["r"]
    rng = np.random.default_rng(0)
    n = 192
    origins = rng.normal(size=(n, 3))
    origins = 1.2 * origins / np.linalg.norm(origins, axis=1, keepdims=True) + [0, 0, 0.5]
    origins[:, 2] = np.abs(origins[:, 2] - 0.5) + 0.5  # above the table
    targets = np.asarray(d.geom_xpos)[rng.integers(0, m.ngeom, n)] + rng.normal(scale=0.03, size=(n, 3))
    targets[: n // 4] = rng.uniform([-1, -1, 0], [1, 1, 0], (n // 4, 3))  # floor
    dirs = targets - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    o, v = jnp.asarray(origins, jnp.float32), jnp.asarray(dirs, jnp.float32)
    ref_t, ref_g = jax.jit(jax.vmap(lambda p, q: mjx.ray(mx, d, p, q)))(o, v)
    t, g = jax.jit(r.intersect)(o, v, d.geom_xpos, d.geom_xmat)
    ref_t, ref_g, t, g = map(np.asarray, (ref_t, ref_g, t, g))
    hit_types = {int(m.geom_type[i]) for i in ref_g[ref_g >= 0]}
    assert len(hit_types) == 5  # every supported primitive type was exercised
    np.testing.assert_array_equal(g, ref_g)
    np.testing.assert_allclose(t[g >= 0], ref_t[g >= 0], rtol=1e-4, atol=1e-5)
    assert np.all(np.isinf(t[g < 0]))


def test_vmap_matches_single(scene):
    single = jax.jit(scene["r"].render)
    for i in (0, 2):
        out = single(_data(scene, i))
        for cam in ("ego", "wrist"):
            ref = jax.tree.map(lambda x, i=i: np.asarray(x[i]), scene["batch"][cam])
            # vmap may reorder fp32 ops: depth to ~1e-5, colours within one level, ids equal almost everywhere
            np.testing.assert_allclose(np.asarray(out[cam]["depth"]), ref["depth"], rtol=1e-5)
            assert np.abs(np.asarray(out[cam]["rgb"]).astype(int) - ref["rgb"]).max() <= 1
            assert np.mean(np.asarray(out[cam]["segmentation"]) == ref["segmentation"]) > 0.999
    b = scene["batch"]["wrist"]
    assert b["rgb"].shape == (3, H, W, 3) and b["rgb"].dtype == jnp.uint8
    assert b["depth"].dtype == jnp.float32 and b["segmentation"].dtype == jnp.int32
    # different datas give different images
    assert not np.array_equal(np.asarray(b["segmentation"][0]), np.asarray(b["segmentation"][1]))


def test_colours_come_from_materials(scene):
    m, r = scene["m"], scene["r"]
    mat = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, n) for n in ("red", "green", "blue")}
    for geom, name in [("red_box", "red"), ("green_ball", "green"), ("blue_capsule", "blue")]:
        np.testing.assert_allclose(r.geom_rgb[_gid(m, geom)], m.mat_rgba[mat[name], :3])
    rgb = np.asarray(scene["batch"]["ego"]["rgb"][0]).astype(int)
    seg = np.asarray(scene["batch"]["ego"]["segmentation"][0])
    for geom, ch in [("red_box", 0), ("green_ball", 1), ("blue_capsule", 2)]:
        px = rgb[seg == _gid(m, geom)]
        assert px.shape[0] > 3
        mean = px.mean(0)
        assert mean[ch] > 1.5 * np.delete(mean, ch).max(), (geom, mean)


def test_project_box_contains_centre_and_pixels(scene):
    m, r, d = scene["m"], scene["r"], _data(scene)
    g = _gid(m, "red_box")
    cam = r.camera(d, "ego")
    box = np.asarray(project_box(d.geom_xpos[g], m.geom_size[g], d.geom_xmat[g], cam))
    uv, _ = project(d.geom_xpos[g], cam)
    assert box[0] < uv[0] < box[2] and box[1] < uv[1] < box[3]
    vv, uu = np.nonzero(np.asarray(scene["batch"]["ego"]["segmentation"][0]) == g)
    assert uu.min() >= box[0] - 0.5 and uu.max() <= box[2] + 0.5
    assert vv.min() >= box[1] - 0.5 and vv.max() <= box[3] + 0.5
    clipped = np.asarray(project_box(d.geom_xpos[g], m.geom_size[g] * 100, d.geom_xmat[g], cam, clip=True))
    assert clipped.min() >= 0 and clipped[2] <= W - 1 and clipped[3] <= H - 1
