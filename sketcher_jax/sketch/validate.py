"""Check a `Sketch` against an image and a `SketchSpec`.

The coordinate frame is the ego-view image in pixels: x in [0, width], y in [0, height]
(a box's bottom-right corner may sit on the far border). Validation is strict by default;
`clip=True` is the forgiving mode for model outputs that overshoot the border by a few
pixels: coordinates at most `max_overshoot` pixels outside are clamped onto the border and
box corners given in the wrong order are swapped. Anything further off is still an error.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from sketcher_jax.sketch.core import Rotation, Sketch, SketchError

if TYPE_CHECKING:
    from sketcher_jax.sketch.arrays import SketchSpec


def validate(
    sketch: Sketch,
    width: float,
    height: float,
    *,
    spec: SketchSpec | None = None,
    clip: bool = False,
    max_overshoot: float = 16.0,
) -> Sketch:
    """Returns `sketch` (clamped when `clip`) or raises `SketchError` naming key, index and problem.

    Checks: finite coordinates inside the image, boxes with x1 < x2 and y1 < y2, known rotation
    axes and directions (guaranteed by `Rotation`), and counts within `spec` when given.
    """
    if not (width > 0 and height > 0):
        raise SketchError(f"image size must be positive, got width={width} height={height}")
    if spec is not None:
        spec.check_counts(sketch)

    def coord(key: str, i: int, name: str, v: float, limit: float) -> float:
        if 0.0 <= v <= limit:
            return v
        if clip and -max_overshoot <= v <= limit + max_overshoot:
            return min(max(v, 0.0), limit)
        side = "width" if name.startswith("x") else "height"
        raise SketchError(f"{key}[{i}]: {name}={v:g} outside the image ({side} {limit:g})")

    def pt(key, i, p, names=("x", "y")):
        return (coord(key, i, names[0], p[0], width), coord(key, i, names[1], p[1], height))

    def seg(key, i, s):
        return pt(key, i, s[:2], ("x1", "y1")) + pt(key, i, s[2:], ("x2", "y2"))

    boxes = []
    for i, b in enumerate(sketch.boxes):
        x1, y1, x2, y2 = seg("bbox", i, b)
        if clip:
            x1, x2 = min(x1, x2), max(x1, x2)
            y1, y2 = min(y1, y2), max(y1, y2)
        if not x1 < x2:
            raise SketchError(f"bbox[{i}]: x1={x1:g} must be < x2={x2:g}")
        if not y1 < y2:
            raise SketchError(f"bbox[{i}]: y1={y1:g} must be < y2={y2:g}")
        boxes.append((x1, y1, x2, y2))

    rotations, per_key = [], {}
    for r in sketch.rotations:  # indices are per JSON key, as the message names the key
        i = per_key[r.key] = per_key.get(r.key, -1) + 1
        rotations.append(Rotation(r.axis, r.direction, pt(r.key, i, r.center)))

    return Sketch(
        boxes=tuple(boxes),
        points=tuple(pt("point", i, p) for i, p in enumerate(sketch.points)),
        star_points=tuple(pt("star_point", i, p) for i, p in enumerate(sketch.star_points)),
        arrows=tuple(seg("arrow", i, a) for i, a in enumerate(sketch.arrows)),
        jagged_arrows=tuple(seg("jagged_arrow", i, a) for i, a in enumerate(sketch.jagged_arrows)),
        rotations=tuple(rotations),
    )
