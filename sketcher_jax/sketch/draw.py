"""OpenCV drawing of a `Sketch` for people: visualisations, videos and the sketch editor.

The look follows the official Action-Sketcher release (red, 2 px, anti-aliased). The glyph
geometry (dot and star sizes, arrowheads, dashes, rotation arcs and axis marks) comes from
`render.Style` and the shared helpers in `sketch.render`, so this drawing matches what the JAX
rasteriser puts in the model's sketch image; see `sketch.render` for the glyph design (rotation:
a 270-degree arc with its head at the end; axis mark x = horizontal bar, y = vertical bar,
z = dot). The model itself never sees OpenCV output.

Coordinates are image pixels with OpenCV's convention (integer x is the centre of column x);
they are passed to OpenCV with 4 fractional bits, so sub-pixel positions are kept.
"""

from __future__ import annotations

import cv2
import numpy as np

from sketcher_jax.sketch.core import Sketch
from sketcher_jax.sketch.render import (
    DEFAULT_STYLE,
    Style,
    arrow_head,
    dash_intervals,
    rotation_arc,
    rotation_head,
    star_polygon,
)

_SHIFT = 4
_ONE = 1 << _SHIFT


def _p(x: float, y: float) -> tuple[int, int]:
    """A point in OpenCV's fixed-point form (`shift` = 4 fractional bits)."""
    return round(float(x) * _ONE), round(float(y) * _ONE)


def _len(v: float) -> int:
    return max(0, round(float(v) * _ONE))


def draw(
    image: np.ndarray,
    sketch: Sketch,
    *,
    color: tuple[int, int, int] = (255, 0, 0),
    thickness: int = 2,
    style: Style = DEFAULT_STYLE,
) -> np.ndarray:
    """A copy of the RGB uint8 `image` [H, W, 3] with `sketch` drawn on it (the input is not modified)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"draw expects a uint8 image [H, W, 3], got {image.dtype} {image.shape}")
    img = np.ascontiguousarray(image).copy()
    col = tuple(int(c) for c in color)
    th = max(1, int(round(thickness)))
    aa = cv2.LINE_AA

    def line(p, q):
        cv2.line(img, _p(*p), _p(*q), col, th, aa, _SHIFT)

    def head(tip, e1, e2):
        line(tip, e1)
        line(tip, e2)

    for x1, y1, x2, y2 in sketch.boxes:
        cv2.rectangle(img, _p(x1, y1), _p(x2, y2), col, th, aa, _SHIFT)
    for x, y in sketch.points:
        cv2.circle(img, _p(x, y), _len(style.point_radius), col, -1, aa, _SHIFT)
    for x, y in sketch.star_points:
        poly = np.round(star_polygon(x, y, style) * _ONE).astype(np.int32)
        cv2.fillPoly(img, [poly], col, aa, _SHIFT)
    for x1, y1, x2, y2 in sketch.arrows:
        line((x1, y1), (x2, y2))
        head((x2, y2), *arrow_head(x1, y1, x2, y2, style))
    for x1, y1, x2, y2 in sketch.jagged_arrows:
        d = np.array([x2 - x1, y2 - y1], np.float64)
        length = float(np.hypot(*d))
        u = d / length if length > 0 else np.array([1.0, 0.0])
        start = np.array([x1, y1], np.float64)
        for s0, s1 in dash_intervals(length, style):
            line(start + s0 * u, start + s1 * u)
        head((x2, y2), *arrow_head(x1, y1, x2, y2, style))
    start_angle, end_angle = rotation_arc(style)
    for r in sketch.rotations:
        cx, cy = r.center
        radius = _len(style.arc_radius)
        cv2.ellipse(img, _p(cx, cy), (radius, radius), 0.0, start_angle, end_angle, col, th, aa, _SHIFT)
        head(*rotation_head(cx, cy, r.direction == "ccw", style))
        m = style.axis_mark_length
        if r.axis == "x":
            line((cx - m, cy), (cx + m, cy))
        elif r.axis == "y":
            line((cx, cy - m), (cx, cy + m))
        else:
            cv2.circle(img, _p(cx, cy), _len(style.axis_dot_radius), col, -1, aa, _SHIFT)
    return img
