"""Visual Sketch: parse, validate, fixed-shape arrays, augmentation, rendering and drawing."""

from sketcher_jax.sketch.arrays import (
    NO_ANCHOR,
    SketchArrays,
    SketchSpec,
    empty,
    from_arrays,
    stack,
    to_arrays,
)
from sketcher_jax.sketch.core import (
    CANONICAL_KEYS,
    ROTATION_AXES,
    ROTATION_DIRECTIONS,
    ROTATION_KEYS,
    Rotation,
    Sketch,
    SketchError,
    box_iou,
)
from sketcher_jax.sketch.draw import draw
from sketcher_jax.sketch.parse import parse
from sketcher_jax.sketch.perturb import perturb
from sketcher_jax.sketch.render import DEFAULT_STYLE, Style, coverage, render
from sketcher_jax.sketch.validate import validate

__all__ = [
    "CANONICAL_KEYS",
    "DEFAULT_STYLE",
    "NO_ANCHOR",
    "ROTATION_AXES",
    "ROTATION_DIRECTIONS",
    "ROTATION_KEYS",
    "Rotation",
    "Sketch",
    "SketchArrays",
    "SketchError",
    "SketchSpec",
    "Style",
    "box_iou",
    "coverage",
    "draw",
    "empty",
    "from_arrays",
    "parse",
    "perturb",
    "render",
    "stack",
    "to_arrays",
    "validate",
]
