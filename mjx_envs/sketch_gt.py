"""Ground-truth Visual Sketch of the current subtask, from geometry projected into the ego camera.

For subtask k ("move object o to goal g, turning it by dyaw"):
  bbox        image box of o's 8 projected box corners; then, with `EnvConfig.reference_box` (off by
              default; `generate --reference-box`) and for tasks whose goal is defined against another
              object (`Task.reference`: "left of the red block", "on the red block"), that object's box
              as the sketch's second box, so that the goal star can be read off a located object rather
              than from empty table (it did not help: WORKSPACE.md)
  point       grasp keypoint: o's projected centre
  star_point  o's goal centre, projected
  arrow       point -> star_point
  rotation    rotation_z_ccw / rotation_z_cw at the grasp point when `task.rotation` says so (rotate_object;
              ccw = counter-clockwise seen from above, which is also how it looks in the ego view)

`gt_arrays` is jittable (one env; vmap for a batch); `to_sketch` turns one env's arrays into a validated
`sketcher_jax.sketch.Sketch` on the host. Pixel conventions are those of `mjx_envs.camera`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mjx_envs import camera as cam
from mjx_envs import scene
from sketcher_jax.sketch import Rotation, Sketch, validate


def ego_camera(env, data) -> cam.Camera:
    return cam.camera_from_data(
        env.mj_model, data, scene.EGO_CAMERA, env.config.image_width, env.config.image_height
    )


def gt_arrays(env, state) -> dict[str, jax.Array]:
    """Per-env ground truth: subtask int32[], bbox f32[4], point f32[2], star f32[2], arrow f32[4],
    rotation int32[] (+1 ccw, -1 cw, 0 none), visible bool[] (all projected points in front), and the
    reference object ref int32[] (-1 for none, and always with `env.config.reference_box` off) with its
    box ref_bbox f32[4] (zeros for none)."""
    task, d = env.task, state.data
    k = env.current_subtask(state.info)
    obj, goal, _ = task.goal(env, d, state.info["task"], k)
    camera = ego_camera(env, d)
    centre = env.obj_pos(d)[obj]
    half = jnp.asarray(env.obj_size)[obj]
    bbox = cam.project_box(centre, half, env.obj_mat(d)[obj], camera)
    ref = task.reference(env, d, state.info["task"], k) if env.config.reference_box else jnp.int32(-1)
    has_ref, r = ref >= 0, jnp.maximum(ref, 0)
    ref_bbox = cam.project_box(env.obj_pos(d)[r], jnp.asarray(env.obj_size)[r], env.obj_mat(d)[r], camera)
    uv, depth = cam.project(jnp.stack([centre, goal]), camera)
    rot = task.rotation(state.info["task"], k)
    return {
        "subtask": state.info["subtask"],
        "bbox": bbox,
        "point": uv[0],
        "star": uv[1],
        "arrow": jnp.concatenate([uv[0], uv[1]]),
        "rotation": jnp.asarray(rot, jnp.int32),
        "visible": jnp.all(depth > 0),
        "ref": ref,
        "ref_bbox": jnp.where(has_ref, ref_bbox, 0.0),
    }


def to_sketch(env, gt: dict, clip: bool = True) -> Sketch:
    """Validated `Sketch` of one env's `gt_arrays` (numpy or jax values, unbatched)."""
    g = jax.tree.map(np.asarray, gt)
    rotations = ()
    if int(g["rotation"]) != 0:
        rotations = (Rotation("z", "ccw" if int(g["rotation"]) > 0 else "cw", tuple(g["point"])),)
    boxes = (tuple(g["bbox"]),)
    if int(g.get("ref", -1)) >= 0:
        boxes += (tuple(g["ref_bbox"]),)
    sketch = Sketch(
        boxes=boxes,
        points=(tuple(g["point"]),),
        star_points=(tuple(g["star"]),),
        arrows=(tuple(g["arrow"]),),
        rotations=rotations,
    )
    return validate(sketch, env.config.image_width, env.config.image_height, clip=clip)
