"""parse / to_json: accepted forms, exact round trips, and SketchError for everything else."""

import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sketcher_jax.sketch import ROTATION_KEYS, Rotation, Sketch, SketchError, parse

FULL = Sketch(
    boxes=[(10, 20, 50, 60), (100, 100, 200, 180)],
    points=[(30, 40)],
    star_points=[(150.5, 90.25)],
    arrows=[(30, 40, 150.5, 90.25)],
    jagged_arrows=[(5, 5, 60, 70)],
    rotations=[Rotation("z", "cw", (30, 40)), Rotation("x", "ccw", (1, 2))],
)


def test_to_json_is_canonical_and_omits_empty():
    s = Sketch(boxes=[(1, 2, 3, 4)], points=[(5, 6)])
    assert s.to_json() == '{"bbox": [[1, 2, 3, 4]], "point": [[5, 6]]}'
    assert Sketch().to_json() == "{}"
    assert list(json.loads(FULL.to_json())) == [
        "bbox",
        "point",
        "star_point",
        "arrow",
        "jagged_arrow",
        "rotation_x_ccw",
        "rotation_z_cw",
    ]


def test_round_trip_full():
    assert parse(FULL.to_json()) == FULL


@pytest.mark.parametrize(
    "text",
    [
        '{"bbox": [[10, 20, 50, 60]], "points": [[30, 40]]}',
        "{'bbox': [[10.0, 20, 50, 60.0]], 'point': [[30, 40]]}",
        '<answer>pick up the red block</answer> <answer>{"bbox": [[10, 20, 50, 60]], "point": [[30, 40]]}'
        "</answer>",
        '<answer>{"bbox": [[10, 20, 50, 60]], "point": [[30, 40]]}</answer>',
        'Temporal: ... Subtask: pick it. Spatial: {not a sketch} Sketch: {"bbox": [[10, 20, 50, 60]], '
        '"point": [[30, 40]]} <EOR>',
        '{"bbox": [10, 20, 50, 60], "point": [30, 40]}',
        'Here is the sketch: {"bbox": [[10, 20, 50, 60]], "point": [[30, 40]]}. Done.',
    ],
)
def test_accepted_forms(text):
    assert parse(text) == Sketch(boxes=[(10, 20, 50, 60)], points=[(30, 40)])


def test_every_rotation_key():
    for key in ROTATION_KEYS:
        s = parse(json.dumps({key: [[1, 2], [3, 4]]}))
        assert [r.key for r in s.rotations] == [key, key]
        assert s.rotations[1].center == (3.0, 4.0)


@pytest.mark.parametrize(
    "text, message",
    [
        ("no sketch here", "no sketch object"),
        ('{"bbox": [[1, 2, 3]]}', "bbox[0]: expected 4 numbers, got 3"),
        ('{"bbox": [[1, 2, 3, 4], [1, 2, "x", 4]]}', "bbox[1][2]: expected a number, got str"),
        ('{"point": [[1, true]]}', "point[0][1]: expected a number, got bool"),
        ('{"arrow": 5}', "arrow: expected a list"),
        ('{"boxes": [[1, 2, 3, 4]]}', "'boxes': unknown sketch key"),
        ('{"rotation_w_cw": [[1, 2]]}', "rotation_w_cw: unknown rotation key"),
        ('{"rotation_z_left": [[1, 2]]}', "rotation_z_left: unknown rotation key"),
        ('{"point": [[1, 2]], "points": [[3, 4]]}', "points: given twice"),
        ('{"point": [[NaN, 2]]}', "non-finite"),
        ('{"point": [[1e999, 2]]}', "non-finite"),
        ('{"bbox": [[1, 2, 3, 4]]', "not closed"),
        ("[1, 2]", "no sketch object"),
        ("{'bbox': [[1, 2, 3, 4]], }}", None),
        ("{1: [[1, 2]]}", "keys must be strings"),
        ("{'point': [[1, 2j]]}", "point[0][1]: expected a number, got complex"),
    ],
)
def test_errors_name_the_problem(text, message):
    if message is None:  # a tolerated trailing comma in a Python literal
        assert parse(text) == Sketch(boxes=[(1, 2, 3, 4)])
        return
    with pytest.raises(SketchError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse(text)


def test_non_string_input():
    with pytest.raises(SketchError, match="must be a str"):
        parse(b'{"bbox": []}')


# -- property tests: no string input raises anything but SketchError -----------------------------


def _parse_or_sketch_error(text):
    try:
        result = parse(text)
    except SketchError:
        return None
    assert isinstance(result, Sketch)
    return result


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.text(alphabet=st.characters(), max_size=200))
def test_random_text(text):
    _parse_or_sketch_error(text)


@settings(max_examples=2000, deadline=None)
@given(st.text(alphabet="{}[]()'\",:.-+eE0123456789 <>/answerSktch_bxpointjagedrz", max_size=120))
def test_random_structural_text(text):
    _parse_or_sketch_error(text)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=5)
        | st.dictionaries(
            st.sampled_from(
                ["bbox", "point", "points", "star_point", "arrow", "jagged_arrow", *ROTATION_KEYS]
            )
            | st.text(max_size=6),
            children,
            max_size=4,
        )
    ),
    max_leaves=20,
)


@settings(max_examples=3000, deadline=None)
@given(json_values)
def test_random_json(value):
    _parse_or_sketch_error(json.dumps(value))
    _parse_or_sketch_error(repr(value))


coords = st.integers(min_value=0, max_value=223)
sketches = st.builds(
    Sketch,
    boxes=st.lists(st.tuples(coords, coords, coords, coords), max_size=3),
    points=st.lists(st.tuples(coords, coords), max_size=3),
    star_points=st.lists(st.tuples(coords, coords), max_size=2),
    arrows=st.lists(st.tuples(coords, coords, coords, coords), max_size=2),
    jagged_arrows=st.lists(st.tuples(coords, coords, coords, coords), max_size=2),
    rotations=st.lists(
        st.builds(
            Rotation, st.sampled_from("xyz"), st.sampled_from(["cw", "ccw"]), st.tuples(coords, coords)
        ),
        max_size=3,
    ),
)


@settings(max_examples=2000, deadline=None)
@given(sketches)
def test_round_trip_property(s):
    assert parse(s.to_json()) == s
    assert parse(f"Temporal: x. Subtask: y. Spatial: z. Sketch: {s.to_json()}<EOR>") == s


@settings(max_examples=3000, deadline=None)
@given(sketches, st.data())
def test_mutations_of_valid_sketches(s, data):
    text = s.to_json()
    ops = data.draw(
        st.lists(
            st.tuples(
                st.sampled_from("dir"), st.integers(0, 10_000), st.sampled_from(list("{}[],:\"' 0-.eaxN"))
            ),
            min_size=1,
            max_size=4,
        )
    )
    for op, pos, ch in ops:
        pos = pos % (len(text) + 1)
        if op == "d":
            text = text[:pos] + text[pos + 1 :]
        elif op == "i":
            text = text[:pos] + ch + text[pos:]
        else:
            text = text[:pos] + ch + text[pos + 1 :]
    _parse_or_sketch_error(text)
