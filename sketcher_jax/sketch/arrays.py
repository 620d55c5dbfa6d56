"""`SketchArrays`: the padded, fixed-shape pytree form of a Visual Sketch for jit/vmap code.

Every primitive kind has a slot array of fixed capacity (from `SketchSpec`) and a validity
mask. Arrow ends and rotation centres that coincide with a keypoint carry the keypoint's
*anchor index* into the concatenation `points ++ star_points` (slot `i < max_points` is
`points[i]`, slot `max_points + j` is `star_points[j]`; -1 means free), so augmentation can
move them together with their point. Arrays may carry leading batch dimensions.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import flax.struct
import jax
import numpy as np

from sketcher_jax.sketch.core import ROTATION_KEYS, Rotation, Sketch, SketchError

NO_ANCHOR = -1


@dataclasses.dataclass(frozen=True)
class SketchSpec:
    """Maximum number of primitives of each kind that `SketchArrays` holds."""

    max_boxes: int = 4
    max_points: int = 8
    max_star_points: int = 4
    max_arrows: int = 4
    max_jagged_arrows: int = 4
    max_rotations: int = 4

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"SketchSpec.{f.name} must be a positive int, got {v!r}")

    def check_counts(self, sketch: Sketch) -> None:
        """Raises `SketchError` if `sketch` has more primitives of a kind than this spec holds."""
        limits = {
            "bbox": self.max_boxes,
            "point": self.max_points,
            "star_point": self.max_star_points,
            "arrow": self.max_arrows,
            "jagged_arrow": self.max_jagged_arrows,
            "rotation": self.max_rotations,
        }
        for key, n in sketch.counts().items():
            if n > limits[key]:
                raise SketchError(f"{key}: {n} primitives exceed the spec's maximum of {limits[key]}")

    @property
    def num_keypoints(self) -> int:
        return self.max_points + self.max_star_points


@flax.struct.dataclass
class SketchArrays:
    """Fixed-shape sketch; shapes below are for one sketch (batches add leading dims).

    boxes f32[B, 4] + box_mask bool[B]; points f32[P, 2] + point_mask bool[P];
    star_points f32[S, 2] + star_mask bool[S]; arrows f32[A, 4] + arrow_mask bool[A] +
    arrow_anchor i32[A, 2] (start, end); jagged_arrows f32[J, 4] + jagged_mask bool[J] +
    jagged_anchor i32[J, 2]; rotations f32[R, 2] (centres) + rotation_mask bool[R] +
    rotation_kind i32[R] (index into `ROTATION_KEYS`) + rotation_anchor i32[R];
    image_size f32[2] (width, height).
    """

    boxes: jax.Array
    box_mask: jax.Array
    points: jax.Array
    point_mask: jax.Array
    star_points: jax.Array
    star_mask: jax.Array
    arrows: jax.Array
    arrow_mask: jax.Array
    arrow_anchor: jax.Array
    jagged_arrows: jax.Array
    jagged_mask: jax.Array
    jagged_anchor: jax.Array
    rotations: jax.Array
    rotation_mask: jax.Array
    rotation_kind: jax.Array
    rotation_anchor: jax.Array
    image_size: jax.Array

    @property
    def spec(self) -> SketchSpec:
        return SketchSpec(
            max_boxes=self.boxes.shape[-2],
            max_points=self.points.shape[-2],
            max_star_points=self.star_points.shape[-2],
            max_arrows=self.arrows.shape[-2],
            max_jagged_arrows=self.jagged_arrows.shape[-2],
            max_rotations=self.rotations.shape[-2],
        )

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.image_size.shape[:-1])

    def keypoints(self) -> tuple[jax.Array, jax.Array]:
        """(f32[..., P+S, 2], bool[..., P+S]): the anchor targets, points then star points."""
        xp = np if isinstance(self.points, np.ndarray) else jax.numpy
        return (
            xp.concatenate([self.points, self.star_points], axis=-2),
            xp.concatenate([self.point_mask, self.star_mask], axis=-1),
        )


def _anchor(p: Sequence[float], keypoints: Sequence[tuple[int, Sequence[float]]], tol: float) -> int:
    """Slot of the nearest keypoint within `tol` pixels of `p`, or NO_ANCHOR."""
    best, best_d = NO_ANCHOR, tol
    for slot, k in keypoints:
        d = max(abs(p[0] - k[0]), abs(p[1] - k[1]))
        if d <= best_d:
            best, best_d = slot, d
    return best


def to_arrays(
    sketch: Sketch,
    spec: SketchSpec = SketchSpec(),
    *,
    width: float = 224,
    height: float = 224,
    anchor_tol: float = 0.5,
) -> SketchArrays:
    """Pads `sketch` into numpy-backed `SketchArrays`; arrow ends and rotation centres within
    `anchor_tol` pixels (per axis) of a keypoint are anchored to it. Raises `SketchError` if a
    kind overflows the spec."""
    spec.check_counts(sketch)
    keypoints = [(i, p) for i, p in enumerate(sketch.points)]
    keypoints += [(spec.max_points + j, p) for j, p in enumerate(sketch.star_points)]

    def slots(items, n, dim):
        values = np.zeros((n, dim), np.float32)
        mask = np.zeros((n,), bool)
        if items:
            values[: len(items)] = np.asarray(items, np.float32)
            mask[: len(items)] = True
        return values, mask

    def segment_anchors(segs, n):
        anchors = np.full((n, 2), NO_ANCHOR, np.int32)
        for i, s in enumerate(segs):
            anchors[i] = (_anchor(s[:2], keypoints, anchor_tol), _anchor(s[2:], keypoints, anchor_tol))
        return anchors

    boxes, box_mask = slots(sketch.boxes, spec.max_boxes, 4)
    points, point_mask = slots(sketch.points, spec.max_points, 2)
    stars, star_mask = slots(sketch.star_points, spec.max_star_points, 2)
    arrows, arrow_mask = slots(sketch.arrows, spec.max_arrows, 4)
    jagged, jagged_mask = slots(sketch.jagged_arrows, spec.max_jagged_arrows, 4)
    rots, rot_mask = slots([r.center for r in sketch.rotations], spec.max_rotations, 2)
    rot_kind = np.zeros((spec.max_rotations,), np.int32)
    rot_anchor = np.full((spec.max_rotations,), NO_ANCHOR, np.int32)
    for i, r in enumerate(sketch.rotations):
        rot_kind[i] = r.kind
        rot_anchor[i] = _anchor(r.center, keypoints, anchor_tol)
    return SketchArrays(
        boxes=boxes,
        box_mask=box_mask,
        points=points,
        point_mask=point_mask,
        star_points=stars,
        star_mask=star_mask,
        arrows=arrows,
        arrow_mask=arrow_mask,
        arrow_anchor=segment_anchors(sketch.arrows, spec.max_arrows),
        jagged_arrows=jagged,
        jagged_mask=jagged_mask,
        jagged_anchor=segment_anchors(sketch.jagged_arrows, spec.max_jagged_arrows),
        rotations=rots,
        rotation_mask=rot_mask,
        rotation_kind=rot_kind,
        rotation_anchor=rot_anchor,
        image_size=np.asarray([width, height], np.float32),
    )


def from_arrays(arrays: SketchArrays, *, decimals: int | None = None) -> Sketch:
    """Inverse of `to_arrays` for one (unbatched) sketch; `decimals` rounds coordinates
    (e.g. 0 after `perturb`, to write integer-pixel JSON)."""
    a = jax.tree.map(np.asarray, arrays)
    if a.image_size.ndim != 1:
        raise ValueError(f"from_arrays takes one sketch; got batch shape {a.batch_shape}")

    def valid(values, mask):
        values = values[mask].astype(np.float64)
        if decimals is not None:
            values = np.round(values, decimals) + 0.0  # + 0.0 turns -0.0 into 0.0
        return tuple(tuple(float(v) for v in row) for row in values)

    centres = valid(a.rotations, a.rotation_mask)
    kinds = a.rotation_kind[a.rotation_mask]
    rotations = []
    for c, k in zip(centres, kinds, strict=True):
        _, axis, direction = ROTATION_KEYS[int(k)].split("_")
        rotations.append(Rotation(axis, direction, c))
    return Sketch(
        boxes=valid(a.boxes, a.box_mask),
        points=valid(a.points, a.point_mask),
        star_points=valid(a.star_points, a.star_mask),
        arrows=valid(a.arrows, a.arrow_mask),
        jagged_arrows=valid(a.jagged_arrows, a.jagged_mask),
        rotations=tuple(rotations),
    )


def stack(arrays: Sequence[SketchArrays]) -> SketchArrays:
    """Stacks sketches of one spec into a batch with a leading dimension."""
    return jax.tree.map(lambda *xs: np.stack(xs), *arrays)


def empty(spec: SketchSpec = SketchSpec(), *, width: float = 224, height: float = 224) -> SketchArrays:
    """All-masked arrays: the sketch of a sample that has none yet."""
    return to_arrays(Sketch(), spec, width=width, height=height)
