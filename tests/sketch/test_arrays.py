"""to_arrays / from_arrays: fixed shapes, masks, anchors, exact round trips, pytree behaviour."""

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sketcher_jax.sketch import (
    NO_ANCHOR,
    Rotation,
    Sketch,
    SketchError,
    SketchSpec,
    empty,
    from_arrays,
    stack,
    to_arrays,
)

SPEC = SketchSpec(
    max_boxes=2, max_points=3, max_star_points=2, max_arrows=2, max_jagged_arrows=2, max_rotations=3
)


def test_shapes_masks_and_anchors():
    s = Sketch(
        boxes=[(1, 2, 30, 40)],
        points=[(10, 10), (50, 60)],
        star_points=[(100, 100)],
        arrows=[(10, 10, 100, 100.3)],
        jagged_arrows=[(0, 0, 50, 60)],
        rotations=[Rotation("x", "ccw", (50, 60)), Rotation("z", "cw", (7, 7))],
    )
    a = to_arrays(s, SPEC, width=320, height=240)
    assert a.boxes.shape == (2, 4) and a.box_mask.tolist() == [True, False]
    assert a.points.shape == (3, 2) and a.point_mask.tolist() == [True, True, False]
    assert a.arrow_anchor.tolist() == [[0, SPEC.max_points], [NO_ANCHOR, NO_ANCHOR]]
    assert a.jagged_anchor[0].tolist() == [NO_ANCHOR, 1]
    assert a.rotation_anchor.tolist() == [1, NO_ANCHOR, NO_ANCHOR]
    assert a.rotation_kind[:2].tolist() == [1, 4]
    assert a.image_size.tolist() == [320, 240]
    assert a.spec == SPEC
    assert from_arrays(a) == Sketch(**{**s.__dict__, "arrows": ((10, 10, 100, np.float32(100.3)),)})


coords = st.integers(min_value=0, max_value=223)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.tuples(coords, coords, coords, coords), max_size=2),
    st.lists(st.tuples(coords, coords), max_size=3),
    st.lists(st.tuples(coords, coords, coords, coords), max_size=2),
    st.lists(
        st.tuples(st.sampled_from("xyz"), st.sampled_from(["cw", "ccw"]), st.tuples(coords, coords)),
        max_size=3,
    ),
)
def test_round_trip_integer_sketches(boxes, points, arrows, rotations):
    s = Sketch(boxes=boxes, points=points, arrows=arrows, rotations=rotations)
    assert from_arrays(to_arrays(s, SPEC)) == s


def test_overflow_is_an_error():
    with pytest.raises(SketchError, match="bbox: 3 primitives exceed"):
        to_arrays(Sketch(boxes=[(1, 1, 2, 2)] * 3), SPEC)


def test_pytree_stack_and_jit():
    a = stack([to_arrays(Sketch(points=[(1, 2)]), SPEC), empty(SPEC)])
    assert a.batch_shape == (2,) and a.points.shape == (2, 3, 2)
    assert len(jax.tree.leaves(a)) == 17
    doubled = jax.jit(lambda x: x.replace(points=x.points * 2))(a)
    assert np.asarray(doubled.points)[0, 0].tolist() == [2, 4]
    with pytest.raises(ValueError, match="takes one sketch"):
        from_arrays(a)
    assert from_arrays(jax.tree.map(lambda x: x[1], a)) == Sketch()


def test_decimals():
    a = to_arrays(Sketch(points=[(1, 2)]), SPEC)
    a = a.replace(points=a.points + np.float32(0.4))
    assert from_arrays(a, decimals=0).points == ((1.0, 2.0),)


def test_spec_rejects_bad_values():
    with pytest.raises(ValueError, match="SketchSpec.max_boxes must be a positive int"):
        SketchSpec(max_boxes=0)
