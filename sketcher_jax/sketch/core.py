"""The host-side Visual Sketch value and its canonical JSON form.

A Visual Sketch is a set of primitives on the ego-view image plane, in pixels:
target boxes, keypoints, goal points (stars), translation arrows (solid and dashed)
and rotation arrows. `Sketch` is an immutable value: parse it from model text with
`sketch.parse`, check it with `sketch.validate`, convert it to the fixed-shape
`SketchArrays` for jitted code with `sketch.to_arrays`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable, Sequence

Point = tuple[float, float]
Segment = tuple[float, float, float, float]

ROTATION_AXES = ("x", "y", "z")
ROTATION_DIRECTIONS = ("cw", "ccw")
# Canonical order of the rotation keys; `Sketch.rotations` is kept sorted by it.
ROTATION_KEYS = tuple(f"rotation_{a}_{d}" for a in ROTATION_AXES for d in ROTATION_DIRECTIONS)
# Canonical JSON keys in the order `to_json` writes them.
CANONICAL_KEYS = ("bbox", "point", "star_point", "arrow", "jagged_arrow", *ROTATION_KEYS)


class SketchError(ValueError):
    """A sketch that cannot be parsed or fails validation; the message names key, index and problem."""


@dataclasses.dataclass(frozen=True)
class Rotation:
    """A rotation arrow about `axis` ('x', 'y' or 'z') in `direction` ('cw' or 'ccw'), drawn at `center`."""

    axis: str
    direction: str
    center: Point

    def __post_init__(self):
        if self.axis not in ROTATION_AXES:
            raise SketchError(f"rotation: unknown axis {self.axis!r}; expected one of {ROTATION_AXES}")
        if self.direction not in ROTATION_DIRECTIONS:
            raise SketchError(
                f"rotation: unknown direction {self.direction!r}; expected one of {ROTATION_DIRECTIONS}"
            )
        object.__setattr__(self, "center", _as_tuple(self.center, 2, "rotation center"))

    @property
    def key(self) -> str:
        return f"rotation_{self.axis}_{self.direction}"

    @property
    def kind(self) -> int:
        """Index into `ROTATION_KEYS` (axis * 2 + direction)."""
        return ROTATION_KEYS.index(self.key)


def _as_tuple(values: Iterable[float], n: int, what: str) -> tuple[float, ...]:
    """`values` as a tuple of `n` finite floats, or a `SketchError` naming `what`."""
    try:
        items = list(values)
    except TypeError:
        raise SketchError(f"{what}: expected a list of {n} numbers, got {type(values).__name__}") from None
    if len(items) != n:
        raise SketchError(f"{what}: expected {n} numbers, got {len(items)}")
    out = []
    for v in items:
        if isinstance(v, bool) or not isinstance(v, int | float) and not hasattr(v, "__float__"):
            raise SketchError(f"{what}: expected numbers, got {type(v).__name__} {v!r:.40}")
        try:
            f = float(v)
        except (TypeError, ValueError, OverflowError):
            raise SketchError(f"{what}: {v!r:.40} is not a number") from None
        if not math.isfinite(f):
            raise SketchError(f"{what}: non-finite coordinate {f}")
        out.append(f)
    return tuple(out)


@dataclasses.dataclass(frozen=True)
class Sketch:
    """A Visual Sketch in ego-view pixel coordinates.

    Attributes:
      boxes: target regions (x1, y1, x2, y2), top-left then bottom-right.
      points: keypoints (x, y), e.g. grasp points.
      star_points: goal points (x, y), drawn as stars.
      arrows: translation arrows (x1, y1, x2, y2), start -> end.
      jagged_arrows: dashed translation arrows (x1, y1, x2, y2).
      rotations: rotation arrows, kept sorted by `ROTATION_KEYS` (stable) so that the value
        equals its JSON round trip.
    """

    boxes: tuple[Segment, ...] = ()
    points: tuple[Point, ...] = ()
    star_points: tuple[Point, ...] = ()
    arrows: tuple[Segment, ...] = ()
    jagged_arrows: tuple[Segment, ...] = ()
    rotations: tuple[Rotation, ...] = ()

    def __post_init__(self):
        def norm(name, items, n):
            return tuple(_as_tuple(v, n, f"{name}[{i}]") for i, v in enumerate(items))

        object.__setattr__(self, "boxes", norm("bbox", self.boxes, 4))
        object.__setattr__(self, "points", norm("point", self.points, 2))
        object.__setattr__(self, "star_points", norm("star_point", self.star_points, 2))
        object.__setattr__(self, "arrows", norm("arrow", self.arrows, 4))
        object.__setattr__(self, "jagged_arrows", norm("jagged_arrow", self.jagged_arrows, 4))
        rotations = tuple(r if isinstance(r, Rotation) else Rotation(*r) for r in self.rotations)
        object.__setattr__(self, "rotations", tuple(sorted(rotations, key=lambda r: r.kind)))

    # -- views ---------------------------------------------------------------------------------

    def is_empty(self) -> bool:
        return not any(self.counts().values())

    def counts(self) -> dict[str, int]:
        """Number of primitives per kind (rotations of all keys counted together)."""
        return {
            "bbox": len(self.boxes),
            "point": len(self.points),
            "star_point": len(self.star_points),
            "arrow": len(self.arrows),
            "jagged_arrow": len(self.jagged_arrows),
            "rotation": len(self.rotations),
        }

    def to_dict(self) -> dict[str, list[list[float]]]:
        """Canonical dict: canonical keys in canonical order, empty lists omitted."""
        out: dict[str, list[list[float]]] = {}
        for key, items in (
            ("bbox", self.boxes),
            ("point", self.points),
            ("star_point", self.star_points),
            ("arrow", self.arrows),
            ("jagged_arrow", self.jagged_arrows),
        ):
            if items:
                out[key] = [[_json_number(v) for v in item] for item in items]
        for r in self.rotations:
            out.setdefault(r.key, []).append([_json_number(v) for v in r.center])
        return out

    def to_json(self) -> str:
        """Canonical JSON (compatible with the official Action-Sketcher release); `parse` inverts it."""
        return json.dumps(self.to_dict(), separators=(", ", ": "))

    @classmethod
    def from_dict(cls, data: dict) -> Sketch:
        """Build from a dict with canonical keys (`"points"` accepted); see `sketch.parse` for text."""
        from sketcher_jax.sketch.parse import sketch_from_dict

        return sketch_from_dict(data)

    def replace(self, **changes) -> Sketch:
        return dataclasses.replace(self, **changes)

    def scaled(self, factor: float) -> Sketch:
        """The same sketch in a frame `factor` times larger (e.g. to draw it on an upscaled image)."""

        def sc(items):
            return tuple(tuple(v * factor for v in item) for item in items)

        return Sketch(
            boxes=sc(self.boxes),
            points=sc(self.points),
            star_points=sc(self.star_points),
            arrows=sc(self.arrows),
            jagged_arrows=sc(self.jagged_arrows),
            rotations=tuple(dataclasses.replace(r, center=sc([r.center])[0]) for r in self.rotations),
        )

    def keypoints(self) -> tuple[Point, ...]:
        """Points that arrows and rotations may be anchored to: `points` then `star_points`."""
        return self.points + self.star_points


def _json_number(v: float) -> int | float:
    """Integral values are written as ints (the common case for model output), others exactly."""
    if math.isfinite(v) and float(v).is_integer() and abs(v) < 2**53:
        return int(v)
    return float(v)


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    """IoU of two (x1, y1, x2, y2) boxes; 0 when either is empty."""
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    area = lambda r: max(0.0, r[2] - r[0]) * max(0.0, r[3] - r[1])  # noqa: E731
    union = area(a) + area(b) - inter
    return inter / union if union > 0 else 0.0
