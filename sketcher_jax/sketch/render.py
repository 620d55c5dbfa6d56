"""Pure-JAX anti-aliased rasteriser for `SketchArrays`: the model's sketch image.

The sketch image the policy sees is drawn by this module in training *and* at inference, so it
is a jit/vmap-friendly function of traced arrays (no host round trip, no OpenCV). OpenCV drawing
for people lives in `sketch.draw`; both take their geometry from `Style` below, so the two draw
the same shapes (tests check that their masks agree).

How it draws: every primitive is turned into a per-pixel distance `e` such that its coverage is
`clip(thickness / 2 + 1 - e, 0, 1)`: the distance to the centre line for strokes (box outlines,
arrow shafts and heads, arcs, axis bars) and `sdf + thickness / 2` for filled shapes (dots, stars).
So every pixel whose centre lies in the shape (within `thickness / 2` of a stroke's centre line)
is fully inked and coverage fades to 0 over the next pixel: the footprint of OpenCV's `LINE_AA`
drawing (fill plus a 1-px anti-aliased rim), so a 2-px stroke here looks like `cv2.line(...,
thickness=2, cv2.LINE_AA)` (about 3 px of ink) and matches `sketch.draw` and the official release.
The union of primitives is the minimum of `e`, so coverage is clipped once per pixel.

Speed: each kind is evaluated for all its slots at once (`[..., N, H, W]`) and reduced over `N`
by a chain of elementwise minimums, so XLA fuses the whole per-pixel evaluation into one loop
and nothing of size `N * H * W` is materialised. Masked slots are moved far off the image instead
of being selected per pixel. Strokes (box outlines aside) are combined as squared distances with
one square root at the end, and dots and stars likewise (stars through `sign * d^2`). Distances
are analytic: Chebyshev distance for the square-cornered box outlines; arrows and their heads in
the arrow's own frame, where the V head folds onto one segment; stars by folding the plane into
one of the star's 10 mirror-symmetric wedges, leaving one edge to measure.

Glyphs (sizes in output pixels, see `Style`):
  * box: outline of the box, square corners;
  * point: filled dot of radius `point_radius`;
  * star_point: filled 5-pointed star, one tip up, radii `star_outer_radius` / `star_inner_radius`;
  * arrow: shaft plus an open V head at the end (`head_length`, clamped to `head_max_fraction` of
    the arrow's length, half-angle `head_angle`);
  * jagged_arrow: the same arrow with a dashed shaft (`dash_length` on, `dash_gap` off, starting
    with a dash at the start point); the head is solid;
  * rotation: a circular arc of radius `arc_radius` spanning `arc_span` degrees around the centre,
    symmetric about the downward direction (the gap is at the top), with a V head at the arc's
    end: for `cw` (clockwise as seen on the image, y down) the arc runs right -> bottom -> left and
    ends up-left; `ccw` mirrors it. The rotation axis is marked at the centre: x by a horizontal
    bar, y by a vertical bar (half-length `axis_mark_length`), z by a dot (`axis_dot_radius`).

Pixel convention (OpenCV's): integer coordinate x is the centre of pixel column x. Sketch
coordinates are in the frame `arrays.image_size` (width, height) and are scaled to the output
`width` x `height`; glyph sizes and thickness are in output pixels.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from sketcher_jax.sketch.arrays import SketchArrays

# Masked slots are moved here (output pixels) so they are far from every pixel.
_FAR = -1.0e4
_EPS = 1.0e-6


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class Style:
    """Glyph geometry shared by the JAX rasteriser and the OpenCV drawer; lengths in pixels.

    Registered as a static pytree (no leaves), so it can be passed to jitted functions as a
    plain argument and is part of the compilation cache key.
    """

    point_radius: float = 4.0
    star_outer_radius: float = 7.0
    star_inner_radius: float = 3.0
    head_length: float = 8.0
    head_angle: float = 30.0  # half-angle of the V head, degrees
    head_max_fraction: float = 0.5  # the head is at most this fraction of the arrow's length
    dash_length: float = 5.0  # centre-line lengths; caps add thickness / 2 + 0.5 each end
    dash_gap: float = 6.0
    arc_radius: float = 10.0
    arc_span: float = 270.0  # degrees
    arc_head_length: float = 6.0
    axis_mark_length: float = 4.0  # half-length of the x/y axis bar
    axis_dot_radius: float = 2.5

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"Style.{f.name} must be a finite number >= 0, got {v!r}")
        if not 0 < self.arc_span < 360:
            raise ValueError(f"Style.arc_span must be in (0, 360) degrees, got {self.arc_span}")
        if not 0 < self.head_angle < 90:
            raise ValueError(f"Style.head_angle must be in (0, 90) degrees, got {self.head_angle}")
        if self.dash_length <= 0:
            raise ValueError("Style.dash_length must be > 0")


DEFAULT_STYLE = Style()


# -- shared geometry (host side; `sketch.draw` uses these, the rasteriser mirrors them) ----------


def head_length(style: Style, length: float) -> float:
    """Length of an arrow's head for an arrow of `length` pixels."""
    return min(style.head_length, style.head_max_fraction * length)


def arrow_head(x1: float, y1: float, x2: float, y2: float, style: Style) -> tuple[np.ndarray, np.ndarray]:
    """The two far ends (f64[2] each) of the V head at (x2, y2); a zero-length arrow gets a point."""
    d = np.array([x2 - x1, y2 - y1], np.float64)
    length = float(np.hypot(*d))
    t = d / length if length * length > _EPS else np.array([1.0, 0.0])
    return _v_head(np.array([x2, y2], np.float64), t, head_length(style, length), style)


def _v_head(tip: np.ndarray, t: np.ndarray, length: float, style: Style) -> tuple[np.ndarray, np.ndarray]:
    a = math.radians(style.head_angle)
    n = np.array([-t[1], t[0]])
    back = -length * math.cos(a) * t
    side = length * math.sin(a) * n
    return tip + back + side, tip + back - side


def dash_intervals(length: float, style: Style) -> list[tuple[float, float]]:
    """(start, end) distances along a dashed shaft of `length` pixels that are drawn."""
    period = style.dash_length + style.dash_gap
    out, s = [], 0.0
    while s < length or (s == 0.0 and length == 0.0):
        out.append((s, min(s + style.dash_length, length)))
        s += period
    return out


def star_polygon(cx: float, cy: float, style: Style) -> np.ndarray:
    """f64[10, 2] vertices of the star at (cx, cy), tip up, alternating outer and inner."""
    k = np.arange(10)
    angle = -np.pi / 2 + k * np.pi / 5  # screen angles (y down): -90 deg is up
    radius = np.where(k % 2 == 0, style.star_outer_radius, style.star_inner_radius)
    return np.stack([cx + radius * np.cos(angle), cy + radius * np.sin(angle)], axis=-1)


def rotation_arc(style: Style) -> tuple[float, float]:
    """(start, end) screen angles of the arc in degrees (clockwise from +x, as `cv2.ellipse` takes)."""
    half = style.arc_span / 2
    return 90.0 - half, 90.0 + half


def rotation_head(cx: float, cy: float, ccw: bool, style: Style) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tip, end1, end2) of the rotation arrow's head: tip at the arc's end, pointing along the arc."""
    half = math.radians(style.arc_span / 2)
    s = 1.0 if ccw else -1.0
    tip = np.array([cx + style.arc_radius * s * math.sin(half), cy + style.arc_radius * math.cos(half)])
    t = np.array([s * math.cos(half), -math.sin(half)])
    return (tip, *_v_head(tip, t, style.arc_head_length, style))


# -- rasteriser -----------------------------------------------------------------------------------


def _sqrt(x: jax.Array) -> jax.Array:
    """Square root with a finite gradient at 0 (off by at most 1e-6 px), so coverage can be differentiated."""
    return jnp.sqrt(x + 1.0e-12)


def _slots(v: jax.Array) -> jax.Array:
    """[..., N] per-slot values -> [..., N, 1, 1] to broadcast against the [H, W] pixel grid."""
    return v[..., None, None]


def _min_slots(x: jax.Array) -> jax.Array:
    """Min over the slot axis of f32[..., N, H, W] -> f32[..., H, W].

    Written as a chain of elementwise minimums rather than a reduction: XLA then fuses the whole
    per-pixel evaluation into one loop, where a reduce makes XLA:CPU materialise [..., N, H, W].
    """
    out = x[..., 0, :, :]
    for i in range(1, x.shape[-3]):
        out = jnp.minimum(out, x[..., i, :, :])
    return out


def _xy(values: jax.Array, mask: jax.Array, scale: jax.Array) -> tuple[jax.Array, ...]:
    """Scaled coordinates of f32[..., N, 2k] slots as 2k arrays f32[..., N]; masked slots far away."""
    v = values.astype(jnp.float32) * jnp.tile(scale, values.shape[-1] // 2)
    v = jnp.where(mask[..., None], v, _FAR)
    return tuple(v[..., i] for i in range(values.shape[-1]))


def _v_head_d2(du, dv, length, style: Style):
    """Squared distance to the V head in its tip frame (du along the direction, dv = |side| offset)."""
    a = math.radians(style.head_angle)
    hu, hv = -length * math.cos(a), length * math.sin(a)
    inv = 1.0 / jnp.maximum(length * length, _EPS)
    h = jnp.clip((du * _slots(hu) + dv * _slots(hv)) * _slots(inv), 0.0, 1.0)
    return (du - h * _slots(hu)) ** 2 + (dv - h * _slots(hv)) ** 2


def _tip_frame(X, Y, tx, ty, ux, uy):
    """(du, |dv|) of pixels relative to tip (tx, ty) and unit direction (ux, uy), all f32[..., N]."""
    rx, ry = X - _slots(tx), Y - _slots(ty)
    du = rx * _slots(ux) + ry * _slots(uy)
    dv = jnp.abs(ry * _slots(ux) - rx * _slots(uy))
    return du, dv


def _arrows_d2(X, Y, segs, mask, scale, style: Style, dashed: bool):
    """Min over slots of the squared distance to arrows f32[..., N, 4] -> f32[..., H, W]."""
    x1, y1, x2, y2 = _xy(segs, mask, scale)
    dx, dy = x2 - x1, y2 - y1
    len2 = dx * dx + dy * dy
    length = _sqrt(len2)
    ok = len2 > _EPS
    safe = jnp.where(ok, length, 1.0)
    ux, uy = jnp.where(ok, dx / safe, 1.0), jnp.where(ok, dy / safe, 0.0)
    du, dv = _tip_frame(X, Y, x2, y2, ux, uy)
    along = jnp.clip(du, -_slots(length), 0.0)  # the nearest shaft point, in [-length, 0]
    d2 = (du - along) ** 2 + dv * dv
    if dashed:
        period = style.dash_length + style.dash_gap
        s = along + _slots(length)  # distance from the start point
        phase = s - period * jnp.floor(s * (1.0 / period))
        gap = jnp.where(
            phase <= style.dash_length, 0.0, jnp.minimum(phase - style.dash_length, period - phase)
        )
        d2 = jnp.maximum(d2, gap * gap)
    head = jnp.minimum(style.head_length, style.head_max_fraction * length)
    d2 = jnp.minimum(d2, _v_head_d2(du, dv, head, style))
    return _min_slots(d2)


def _boxes_e(X, Y, boxes, mask, scale):
    """Min over slots of the Chebyshev distance to box outlines f32[..., N, 4] -> f32[..., H, W]."""
    x1, y1, x2, y2 = _xy(boxes, mask, scale)
    cx, cy = (x1 + x2) * 0.5, (y1 + y2) * 0.5
    hx, hy = jnp.abs(x2 - x1) * 0.5, jnp.abs(y2 - y1) * 0.5
    qx = jnp.abs(X - _slots(cx)) - _slots(hx)
    qy = jnp.abs(Y - _slots(cy)) - _slots(hy)
    return _min_slots(jnp.abs(jnp.maximum(qx, qy)))


def _points_d(X, Y, points, mask, scale):
    """Min over slots of the distance to point centres f32[..., N, 2] -> f32[..., H, W]."""
    x, y = _xy(points, mask, scale)
    d2 = (X - _slots(x)) ** 2 + (Y - _slots(y)) ** 2
    return _sqrt(_min_slots(d2))


def _reflect(qx, qy, angle_deg: float):
    """Mirror points on the clockwise side of the line through 0 at `angle_deg` (math frame) onto it."""
    a = math.radians(angle_deg)
    nx, ny = math.sin(a), -math.cos(a)
    k = 2.0 * jnp.maximum(qx * nx + qy * ny, 0.0)
    return qx - k * nx, qy - k * ny


def _stars_sdf(X, Y, stars, mask, scale, style: Style):
    """Min over slots of the signed distance to stars f32[..., N, 2] -> f32[..., H, W] (< 0 inside)."""
    x, y = _xy(stars, mask, scale)
    # Math frame (y up). Fold into the wedge between the tip at 90 deg and the inner vertex at
    # 54 deg; the star's mirror lines are every 36 degrees, so three folds suffice.
    qx = jnp.abs(X - _slots(x))
    qy = _slots(y) - Y
    qx, qy = _reflect(qx, qy, 18.0)
    qx, qy = _reflect(qx, qy, 54.0)
    qx = jnp.abs(qx)
    r_out, r_in = style.star_outer_radius, style.star_inner_radius
    bx, by = r_in * math.cos(math.radians(54)), r_in * math.sin(math.radians(54)) - r_out  # I - T
    px, py = qx, qy - r_out  # relative to the tip T = (0, r_out)
    h = jnp.clip((px * bx + py * by) * (1.0 / max(bx * bx + by * by, _EPS)), 0.0, 1.0)
    d2 = (px - h * bx) ** 2 + (py - h * by) ** 2
    inside = bx * py - by * px < 0  # the centre's side of the edge T -> I
    m = _min_slots(jnp.where(inside, -d2, d2))  # sign * d^2 is monotone in the signed distance
    return jnp.sign(m) * _sqrt(jnp.abs(m))


def _rotations(X, Y, centres, mask, kind, scale, style: Style):
    """(squared distance to arcs, heads and axis bars, distance to z-axis dot centres), f32[..., H, W]."""
    cx, cy = _xy(centres, mask, scale)
    half = math.radians(style.arc_span / 2)
    sin_h, cos_h = math.sin(half), math.cos(half)
    ra = style.arc_radius
    # Arc, symmetric about the downward (+y) axis: fold x, then either the ring distance or the
    # distance to the arc's end when the pixel lies beyond the end's ray.
    qx = jnp.abs(X - _slots(cx))
    qy = Y - _slots(cy)
    beyond = sin_h * qy - cos_h * qx < 0
    q2 = qx * qx + qy * qy
    ring2 = jnp.maximum(q2 - 2.0 * ra * _sqrt(q2) + ra * ra, 0.0)  # (|q| - ra)^2, one use of sqrt
    d2 = jnp.where(beyond, (qx - ra * sin_h) ** 2 + (qy - ra * cos_h) ** 2, ring2)
    # Head at the arc's end, pointing along the direction of rotation.
    s = jnp.where(kind % 2 == 1, 1.0, -1.0)  # ccw: +1 (ROTATION_DIRECTIONS = cw, ccw)
    tx, ty = cx + ra * sin_h * s, cy + ra * cos_h
    du, dv = _tip_frame(X, Y, tx, ty, s * cos_h, jnp.full_like(s, -sin_h))
    d2 = jnp.minimum(d2, _v_head_d2(du, dv, jnp.full_like(s, style.arc_head_length), style))
    # Axis mark: x a horizontal bar, y a vertical bar (strokes), z a dot. Each slot draws only its
    # own mark; the other is pushed out of reach by a per-slot offset, so no per-pixel select.
    axis = kind // 2
    far = _FAR * _FAR
    mx = jnp.where(axis == 0, style.axis_mark_length, 0.0)
    my = jnp.where(axis == 1, style.axis_mark_length, 0.0)
    bar2 = jnp.maximum(qx - _slots(mx), 0.0) ** 2 + jnp.maximum(jnp.abs(qy) - _slots(my), 0.0) ** 2
    d2 = jnp.minimum(d2, bar2 + _slots(jnp.where(axis == 2, far, 0.0)))
    dot2 = q2 + _slots(jnp.where(axis == 2, 0.0, far))
    return _min_slots(d2), _sqrt(_min_slots(dot2))


def coverage(
    arrays: SketchArrays,
    height: int,
    width: int,
    *,
    thickness: float | jax.Array = 2.0,
    style: Style = DEFAULT_STYLE,
) -> jax.Array:
    """Anti-aliased coverage f32[..., height, width] in [0, 1] of all valid primitives (their union).

    `arrays` may carry leading batch dims `...` (those of `arrays.image_size[..., 2]`). `height`,
    `width` and `style` are static; `thickness` (stroke width in output pixels) may be traced.
    Masked slots contribute nothing.
    """
    a = arrays
    f32 = jnp.float32
    t = jnp.asarray(thickness, f32)
    size = jnp.asarray(a.image_size, f32)
    target = jnp.array([width, height], f32)
    scale = jnp.where(size > 0, target / jnp.where(size > 0, size, 1.0), 1.0)[..., None, :]  # [..., 1, 2]
    X = jnp.arange(width, dtype=f32)
    Y = jnp.arange(height, dtype=f32)[:, None]

    stroke_d2 = jnp.minimum(
        _arrows_d2(X, Y, a.arrows, a.arrow_mask, scale, style, dashed=False),
        _arrows_d2(X, Y, a.jagged_arrows, a.jagged_mask, scale, style, dashed=True),
    )
    rot_d2, rot_dot = _rotations(X, Y, a.rotations, a.rotation_mask, a.rotation_kind, scale, style)
    e = _sqrt(jnp.minimum(stroke_d2, rot_d2))
    e = jnp.minimum(e, rot_dot - (style.axis_dot_radius - t / 2))
    e = jnp.minimum(e, _boxes_e(X, Y, a.boxes, a.box_mask, scale))
    e = jnp.minimum(e, _points_d(X, Y, a.points, a.point_mask, scale) - (style.point_radius - t / 2))
    e = jnp.minimum(e, _stars_sdf(X, Y, a.star_points, a.star_mask, scale, style) + t / 2)
    return jnp.clip(t / 2 + 1.0 - e, 0.0, 1.0)


@jax.custom_jvp
def _materialise(x: jax.Array) -> jax.Array:
    """Identity on coverage in [0, 1] (to an ulp; 0 and 1 exactly) that XLA computes once.

    `sqrt(x) * sqrt(x)`: the square root is an "expensive" op to XLA, so it materialises `x`
    instead of fusing the whole coverage evaluation into the per-channel blend that consumes it,
    which would run it once per channel (render is 1.6x faster on CPU). Its derivative is 1.
    """
    root = jnp.sqrt(x)
    return root * root


_materialise.defjvp(lambda primals, tangents: (_materialise(primals[0]), tangents[0]))


def render(
    image: jax.Array,
    arrays: SketchArrays,
    *,
    color: tuple[float, float, float] | jax.Array = (255, 0, 0),
    thickness: float | jax.Array = 2.0,
    alpha: float | jax.Array = 1.0,
    style: Style = DEFAULT_STYLE,
) -> jax.Array:
    """Composites the sketch over `image`: `image + alpha * coverage * (color - image)`.

    image: uint8 or float [..., H, W, 3]; float images are taken to be in [0, 1] (the output is
      clipped to it) and uint8 ones in [0, 255]. The result has the image's dtype and shape.
    arrays: sketches whose batch dims broadcast against the image's (one sketch may be drawn on
      a batch of images).
    color: RGB in 0-255 for every image dtype (divided by 255 for float images).
    `color`, `thickness` and `alpha` may be traced; `style` is static (see `Style`). Works under
    `jax.jit` and `jax.vmap`.
    """
    image = jnp.asarray(image)
    if image.ndim < 3 or image.shape[-1] != 3:
        raise ValueError(f"render expects an image [..., H, W, 3], got shape {image.shape}")
    h, w = image.shape[-3], image.shape[-2]
    cov = _materialise(coverage(arrays, h, w, thickness=thickness, style=style))
    weight = (jnp.asarray(alpha, jnp.float32) * cov)[..., None]
    c = jnp.asarray(color, jnp.float32)
    if jnp.issubdtype(image.dtype, jnp.integer):
        base = image.astype(jnp.float32)
        out = jnp.clip(jnp.round(base + weight * (c - base)), 0, 255)
    else:
        base = image.astype(jnp.float32)
        out = jnp.clip(base + weight * (c / 255.0 - base), 0.0, 1.0)
    if out.shape != image.shape:
        raise ValueError(
            f"sketch batch {cov.shape[:-2]} does not broadcast to the image batch {image.shape[:-3]}"
        )
    return out.astype(image.dtype)
