"""Sample dicts -> the model's `Batch`: where the data format meets the model.

`data.samples` defines the sample dict (images u8 with the reference view in slot 2, the sketch as
`sketch/<field>` arrays, tokens and masks, action targets); `models.model` defines `Batch` /
`Observation`. `model_batch` turns the one into the other and renders the sketch image on the way,
with the same JAX rasteriser (`sketch.render`) in training (`train.step`) and in the agent
(`agent.Policy`). This module imports both packages, so neither has to import the other.

With `sketch_state` the state's last `SKETCH_STATE_DIMS` dims also carry the sketch's grasp point and
goal as numbers (`sketch_state`), so the action expert reads them next to the pose in its own stream.
Why: a policy cloned from the expert needs the object and goal to about 1 cm (benchmarks/privileged_bc.py:
given them exactly it succeeds on 127 / 128 held-out layouts, 2 cm off on 66 / 128; given the sketch's two
points in whole 64-px pixels on 120 / 128). The sketch image holds that, but 1,500-3,000 updates never
taught the expert to read it off the pixels (swapping the sketch image moved the chunk by 2-17 mm).
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

from sketcher_jax.data.samples import sketch_arrays
from sketcher_jax.data.transforms import SKETCH_STATE_DIMS
from sketcher_jax.models.model import Batch, Observation
from sketcher_jax.sketch import SketchArrays, render

# How the sketch is drawn on the model's sketch image (training, the agent, and stage 0's drawn frames).
SKETCH_COLOR, SKETCH_THICKNESS = (255, 0, 0), 2.0


def _first(xy: jnp.ndarray, mask: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The first valid row of xy f32[B, K, 2] (zeros if none) and whether there is one bool[B]."""
    i = jnp.argmax(mask, axis=-1)
    return jnp.take_along_axis(xy, i[:, None, None], axis=1)[:, 0], jnp.any(mask, axis=-1)


def sketch_state(arrays: SketchArrays, valid: jnp.ndarray) -> jnp.ndarray:
    """f32[B, SKETCH_STATE_DIMS = 6] of a batch of sketches: the grasp point (the first keypoint, else the
    first box's centre) and the goal (the first star, else the first arrow's end), each as (u, v)
    scaled to [-1, 1] by the image size, then one presence flag each; zeros where not `valid` bool[B]."""
    boxes = arrays.boxes.reshape(*arrays.boxes.shape[:-1], 2, 2).mean(-2)
    pt, has_pt = _first(arrays.points, arrays.point_mask)
    box, has_box = _first(boxes, arrays.box_mask)
    star, has_star = _first(arrays.star_points, arrays.star_mask)
    end, has_end = _first(arrays.arrows[..., 2:], arrays.arrow_mask)
    grasp = jnp.where(has_pt[:, None], pt, box)
    goal = jnp.where(has_star[:, None], star, end)
    size = arrays.image_size.reshape(-1, 1, 2)
    uv = jnp.stack([grasp, goal], axis=1) / size * 2.0 - 1.0  # [B, 2, 2]
    present = jnp.stack([has_pt | has_box, has_star | has_end], axis=1)
    uv = jnp.where(present[..., None], uv, 0.0)
    out = jnp.concatenate([uv.reshape(-1, 4), present.astype(jnp.float32)], axis=1)
    return jnp.where(valid[:, None], out, 0.0)


def model_batch(
    batch: dict[str, Any],
    *,
    sketch: SketchArrays | None = None,
    render_sketch: bool = True,
    sketch_in_state: bool = False,
    color=SKETCH_COLOR,
    thickness=SKETCH_THICKNESS,
) -> Batch:
    """`models.model.Batch` from a batched sample dict (jittable): the sketch (the batch's own, or
    `sketch`, e.g. perturbed by the train step) is rendered onto the reference view (slot 2) where
    `sketch_valid`, and images go from u8 to f32 in [-1, 1]; with `sketch_in_state` the same sketch's
    `sketch_state` fills the state's last `SKETCH_STATE_DIMS` dims (the padding the samples leave
    there, `data.samples.pad_dims`). Training and the agent share this."""
    images = jnp.asarray(batch["images"])
    arrays = sketch_arrays(batch) if sketch is None else sketch
    valid = jnp.asarray(batch["sketch_valid"])
    if render_sketch:
        ref = images[:, 2]
        drawn = render(ref, arrays, color=color, thickness=thickness)
        images = images.at[:, 2].set(jnp.where(valid[:, None, None, None], drawn, ref))
    state = jnp.asarray(batch["state"])
    if sketch_in_state:
        state = state.at[:, -SKETCH_STATE_DIMS:].set(sketch_state(arrays, valid).astype(state.dtype))
    obs = Observation(
        images=images.astype(jnp.float32) / 127.5 - 1.0,
        image_mask=jnp.asarray(batch["image_mask"]),
        tokens=jnp.asarray(batch["tokens"]),
        input_mask=jnp.asarray(batch["input_mask"]),
        ar_mask=jnp.asarray(batch["ar_mask"]),
        state=state,
    )
    return Batch(
        obs=obs,
        loss_mask=jnp.asarray(batch["loss_mask"]),
        actions=jnp.asarray(batch["actions"]),
        action_mask=jnp.asarray(batch["action_mask"]),
    )
