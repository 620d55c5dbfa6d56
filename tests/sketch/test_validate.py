"""validate: bounds, box order, spec counts, and the forgiving clip mode."""

import pytest

from sketcher_jax.sketch import Rotation, Sketch, SketchError, SketchSpec, validate


def test_valid_sketch_passes_unchanged():
    s = Sketch(boxes=[(0, 0, 224, 224)], points=[(0, 0), (224, 224)], rotations=[Rotation("y", "cw", (5, 5))])
    assert validate(s, 224, 224) == s


@pytest.mark.parametrize(
    "sketch, message",
    [
        (Sketch(boxes=[(10, 10, 5, 20)]), r"bbox\[0\]: x1=10 must be < x2=5"),
        (Sketch(boxes=[(1, 1, 2, 2), (10, 30, 20, 30)]), r"bbox\[1\]: y1=30 must be < y2=30"),
        (Sketch(points=[(225, 3)]), r"point\[0\]: x=225 outside the image \(width 224\)"),
        (Sketch(star_points=[(3, -1)]), r"star_point\[0\]: y=-1 outside the image \(height 224\)"),
        (Sketch(arrows=[(0, 0, 10, 300)]), r"arrow\[0\]: y2=300 outside"),
        (
            Sketch(rotations=[Rotation("z", "cw", (1, 1)), Rotation("z", "cw", (1, 500))]),
            r"rotation_z_cw\[1\]: y=500 outside",
        ),
    ],
)
def test_errors(sketch, message):
    with pytest.raises(SketchError, match=message):
        validate(sketch, 224, 224)


def test_rotation_axis_and_direction_checked():
    with pytest.raises(SketchError, match="unknown axis 'w'"):
        Rotation("w", "cw", (1, 1))
    with pytest.raises(SketchError, match="unknown direction 'up'"):
        Rotation("x", "up", (1, 1))


def test_non_finite_rejected_at_construction():
    with pytest.raises(SketchError, match=r"point\[0\]: non-finite"):
        Sketch(points=[(float("nan"), 1)])


def test_spec_counts():
    s = Sketch(points=[(1, 1)] * 3)
    validate(s, 224, 224, spec=SketchSpec(max_points=3))
    with pytest.raises(SketchError, match="point: 3 primitives exceed the spec's maximum of 2"):
        validate(s, 224, 224, spec=SketchSpec(max_points=2))


def test_clip_mode():
    s = Sketch(boxes=[(-3, 10, 230, 5)], points=[(226, -2)], arrows=[(0, 0, 240, 10)])
    out = validate(s, 224, 224, clip=True)
    assert out.boxes == ((0, 5, 224, 10),)  # clamped and corners reordered
    assert out.points == ((224, 0),)
    assert out.arrows == ((0, 0, 224, 10),)
    with pytest.raises(SketchError, match=r"point\[0\]: x=300"):
        validate(Sketch(points=[(300, 1)]), 224, 224, clip=True)
    with pytest.raises(SketchError, match=r"bbox\[0\]: x1=0 must be < x2=0"):
        validate(Sketch(boxes=[(-5, 1, -1, 9)]), 224, 224, clip=True)


def test_bad_image_size():
    with pytest.raises(SketchError, match="image size must be positive"):
        validate(Sketch(), 0, 224)
