"""Sample dicts -> the model's `Batch`: where the data format meets the model.

`data.samples` defines the sample dict (images u8 with the reference view in slot 2, the sketch as
`sketch/<field>` arrays, tokens and masks, action targets); `models.model` defines `Batch` /
`Observation`. `model_batch` turns the one into the other and renders the sketch image on the way,
with the same JAX rasteriser (`sketch.render`) in training (`train.step`) and in the agent
(`agent.Policy`). This module imports both packages, so neither has to import the other.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

from sketcher_jax.data.samples import sketch_arrays
from sketcher_jax.models.model import Batch, Observation
from sketcher_jax.sketch import SketchArrays, render

# How the sketch is drawn on the model's sketch image (training, the agent, and stage 0's drawn frames).
SKETCH_COLOR, SKETCH_THICKNESS = (255, 0, 0), 2.0


def model_batch(
    batch: dict[str, Any],
    *,
    sketch: SketchArrays | None = None,
    render_sketch: bool = True,
    color=SKETCH_COLOR,
    thickness=SKETCH_THICKNESS,
) -> Batch:
    """`models.model.Batch` from a batched sample dict (jittable): the sketch (the batch's own, or
    `sketch`, e.g. perturbed by the train step) is rendered onto the reference view (slot 2) where
    `sketch_valid`, and images go from u8 to f32 in [-1, 1]. Training and the agent share this."""
    images = jnp.asarray(batch["images"])
    if render_sketch:
        ref = images[:, 2]
        arrays = sketch_arrays(batch) if sketch is None else sketch
        drawn = render(ref, arrays, color=color, thickness=thickness)
        valid = jnp.asarray(batch["sketch_valid"])[:, None, None, None]
        images = images.at[:, 2].set(jnp.where(valid, drawn, ref))
    obs = Observation(
        images=images.astype(jnp.float32) / 127.5 - 1.0,
        image_mask=jnp.asarray(batch["image_mask"]),
        tokens=jnp.asarray(batch["tokens"]),
        input_mask=jnp.asarray(batch["input_mask"]),
        ar_mask=jnp.asarray(batch["ar_mask"]),
        state=jnp.asarray(batch["state"]),
    )
    return Batch(
        obs=obs,
        loss_mask=jnp.asarray(batch["loss_mask"]),
        actions=jnp.asarray(batch["actions"]),
        action_mask=jnp.asarray(batch["action_mask"]),
    )
