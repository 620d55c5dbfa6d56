"""Stage-3 sketch augmentation, on the accelerator inside the jitted train step.

Every valid box becomes a random box with IoU >= `min_iou` to the original; every keypoint
and goal point moves to a uniform sample inside a disc of radius `point_radius`; arrow ends
and rotation centres anchored to a keypoint move by exactly that keypoint's displacement,
free ones are jittered like points. Masked slots are returned unchanged and all coordinates
stay inside the image.

Boxes are drawn by vectorised rejection sampling: `num_candidates` boxes whose four edges
move uniformly by up to `box_jitter` of the box's width/height (shrinking linearly over the
candidates, so a late candidate almost surely passes) are clipped to the image and the first
with IoU >= `min_iou` is kept (the original only if none passes). The first candidate passes
about 43% of the time at the defaults, so boxes really move and the mean IoU stays well
below 1 (about 0.87 at min_iou=0.8).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sketcher_jax.sketch.arrays import SketchArrays


def box_iou(a: jax.Array, b: jax.Array) -> jax.Array:
    """IoU of boxes f32[..., 4] (x1, y1, x2, y2) -> f32[...]; 0 for empty unions."""
    iw = jnp.maximum(0.0, jnp.minimum(a[..., 2], b[..., 2]) - jnp.maximum(a[..., 0], b[..., 0]))
    ih = jnp.maximum(0.0, jnp.minimum(a[..., 3], b[..., 3]) - jnp.maximum(a[..., 1], b[..., 1]))
    inter = iw * ih

    def area(r):
        return jnp.maximum(0.0, r[..., 2] - r[..., 0]) * jnp.maximum(0.0, r[..., 3] - r[..., 1])

    union = area(a) + area(b) - inter
    return jnp.where(union > 0, inter / jnp.where(union > 0, union, 1.0), 0.0)


def default_box_jitter(min_iou: float) -> float:
    """Edge jitter (fraction of box size); at min_iou=0.8 about 43% of first candidates pass."""
    return 0.6 * (1.0 - min_iou)


def _disc(key: jax.Array, shape: tuple[int, ...], radius: float) -> jax.Array:
    """Uniform samples in a disc of `radius`: f32[*shape, 2]."""
    k_r, k_t = jax.random.split(key)
    r = radius * jnp.sqrt(jax.random.uniform(k_r, shape))
    theta = jax.random.uniform(k_t, shape, maxval=2 * jnp.pi)
    return jnp.stack([r * jnp.cos(theta), r * jnp.sin(theta)], axis=-1)


def _clip_xy(xy: jax.Array, size: jax.Array) -> jax.Array:
    return jnp.clip(xy, 0.0, size)


def _perturb_boxes(key, boxes, mask, size, min_iou, box_jitter, num_candidates):
    """boxes f32[B, 4] -> f32[B, 4], each valid box re-drawn with IoU >= min_iou."""
    wh = jnp.concatenate([boxes[:, 2:] - boxes[:, :2]] * 2, axis=-1)  # [B, 4]
    u = jax.random.uniform(key, (num_candidates, *boxes.shape), minval=-1.0, maxval=1.0)
    scale = box_jitter * (1.0 - jnp.arange(num_candidates) / num_candidates)  # shrinking fallback
    cand = boxes + u * scale[:, None, None] * wh  # [K, B, 4]
    cand = jnp.concatenate([_clip_xy(cand[..., :2], size), _clip_xy(cand[..., 2:], size)], axis=-1)
    ok = (box_iou(cand, boxes) >= min_iou) & (cand[..., 2] > cand[..., 0]) & (cand[..., 3] > cand[..., 1])
    first = jnp.argmax(ok, axis=0)  # [B]; 0 when none passes, then `any_ok` is False
    chosen = jnp.take_along_axis(cand, first[None, :, None], axis=0)[0]
    keep = mask & jnp.any(ok, axis=0)
    return jnp.where(keep[:, None], chosen, boxes)


def _follow(key, xy, anchor, kp_delta, size, radius):
    """Moves coordinates f32[N, 2] by their anchor's displacement, or jitters free ones."""
    jitter = _disc(key, xy.shape[:-1], radius)
    anchored = anchor >= 0
    delta = jnp.where(anchored[:, None], kp_delta[jnp.maximum(anchor, 0)], jitter)
    return _clip_xy(xy + delta, size)


def perturb(
    key: jax.Array,
    arrays: SketchArrays,
    *,
    min_iou: float = 0.8,
    point_radius: float = 5.0,
    box_jitter: float | None = None,
    num_candidates: int = 32,
) -> SketchArrays:
    """Augments one sketch (vmap it for a batch). Deterministic per `key`.

    Args:
      key: PRNG key.
      arrays: an unbatched `SketchArrays`.
      min_iou: every valid box keeps IoU >= min_iou with its original.
      point_radius: radius in pixels of the uniform disc for points and free arrow ends.
      box_jitter: maximum edge displacement as a fraction of the box size; by default
        `default_box_jitter(min_iou)`.
      num_candidates: rejection-sampling candidates per box (static).
    """
    if arrays.image_size.ndim != 1:
        raise ValueError(f"perturb takes one sketch; vmap it over batch shape {arrays.batch_shape}")
    if not 0.0 < min_iou <= 1.0:
        raise ValueError(f"min_iou must be in (0, 1], got {min_iou}")
    if point_radius < 0:
        raise ValueError(f"point_radius must be >= 0, got {point_radius}")
    jitter = default_box_jitter(min_iou) if box_jitter is None else box_jitter
    size = jnp.asarray(arrays.image_size, jnp.float32)
    k_box, k_pt, k_star, k_arrow, k_jag, k_rot = jax.random.split(key, 6)

    boxes = _perturb_boxes(
        k_box, jnp.asarray(arrays.boxes), arrays.box_mask, size, min_iou, jitter, num_candidates
    )

    def move_points(k, xy, mask):
        xy = jnp.asarray(xy)
        return jnp.where(mask[:, None], _clip_xy(xy + _disc(k, xy.shape[:-1], point_radius), size), xy)

    points = move_points(k_pt, arrays.points, arrays.point_mask)
    stars = move_points(k_star, arrays.star_points, arrays.star_mask)
    old_kp, _ = arrays.keypoints()
    kp_delta = jnp.concatenate([points, stars], axis=0) - jnp.asarray(old_kp)

    def move_segments(k, segs, mask, anchor):
        segs = jnp.asarray(segs)
        ends = segs.reshape(-1, 2, 2).reshape(-1, 2)  # [N*2, 2]: start, end, start, end, ...
        moved = _follow(k, ends, jnp.asarray(anchor).reshape(-1), kp_delta, size, point_radius)
        return jnp.where(mask[:, None], moved.reshape(segs.shape), segs)

    arrows = move_segments(k_arrow, arrays.arrows, arrays.arrow_mask, arrays.arrow_anchor)
    jagged = move_segments(k_jag, arrays.jagged_arrows, arrays.jagged_mask, arrays.jagged_anchor)
    centres = jnp.asarray(arrays.rotations)
    rotations = jnp.where(
        arrays.rotation_mask[:, None],
        _follow(k_rot, centres, jnp.asarray(arrays.rotation_anchor), kp_delta, size, point_radius),
        centres,
    )
    return arrays.replace(
        boxes=boxes,
        points=points,
        star_points=stars,
        arrows=arrows,
        jagged_arrows=jagged,
        rotations=rotations,
    )
