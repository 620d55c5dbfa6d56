"""Parse Visual Sketches out of the text that models and datasets emit.

Accepted forms:
  * a bare JSON object: `{"bbox": [[10, 20, 50, 60]], "point": [[30, 40]]}`;
  * a Python-literal dict with single quotes: `{'bbox': [[10, 20, 50, 60]]}`;
  * text whose sketch sits in the *second* of two `<answer>...</answer>` blocks (the official
    release writes the subtask in the first and the sketch in the second), or in the only one;
  * our own reasoning text, where the object follows `Sketch:`;
  * any text holding exactly one such object (the first balanced `{...}` is taken).
Keys are the canonical ones (`core.CANONICAL_KEYS`), with `"points"` accepted for `"point"`.
A primitive may be given as a flat list (`"bbox": [1, 2, 3, 4]`) instead of a list of lists.
Numbers are ints or floats; booleans, strings and non-finite values are rejected.

Every failure raises `SketchError`, whatever the input string is.
"""

from __future__ import annotations

import ast
import json
import re
import warnings

from sketcher_jax.sketch.core import (
    ROTATION_AXES,
    ROTATION_DIRECTIONS,
    Rotation,
    Sketch,
    SketchError,
)

_ANSWER = re.compile(r"<answer>(.*?)</answer>", re.DOTALL | re.IGNORECASE)
_SKETCH_MARK = "Sketch:"
_ALIASES = {"points": "point"}
_ARITY = {"bbox": 4, "point": 2, "star_point": 2, "arrow": 4, "jagged_arrow": 4}
_FIELD = {
    "bbox": "boxes",
    "point": "points",
    "star_point": "star_points",
    "arrow": "arrows",
    "jagged_arrow": "jagged_arrows",
}
# A sketch is small; this guards literal_eval and json against pathological inputs.
MAX_SKETCH_CHARS = 100_000


def parse(text: str) -> Sketch:
    """Parse a sketch from model or dataset text; raises `SketchError` naming the problem."""
    if not isinstance(text, str):
        raise SketchError(f"sketch text must be a str, got {type(text).__name__}")
    obj_text = _find_object(_select_region(text))
    return sketch_from_dict(_decode(obj_text))


def _select_region(text: str) -> str:
    answers = _ANSWER.findall(text)
    if len(answers) >= 2:
        return answers[1]
    if len(answers) == 1:
        return answers[0]
    idx = text.rfind(_SKETCH_MARK)
    return text[idx + len(_SKETCH_MARK) :] if idx >= 0 else text


def _find_object(text: str) -> str:
    """The first balanced `{...}` in `text`, skipping braces inside quoted strings."""
    start = text.find("{")
    if start < 0:
        raise SketchError("no sketch object found: expected a '{...}' dict of primitives")
    depth, quote, escaped = 0, None, False
    for i in range(start, len(text)):
        c = text[i]
        if quote:
            if escaped:
                escaped = False
            elif c == "\\":
                escaped = True
            elif c == quote:
                quote = None
        elif c in "\"'":
            quote = c
        elif c == "{":
            depth += 1
        elif c == "}":
            depth -= 1
            if depth == 0:
                return text[start : i + 1]
    raise SketchError("sketch object is not closed: missing '}'")


def _decode(obj_text: str) -> dict:
    if len(obj_text) > MAX_SKETCH_CHARS:
        raise SketchError(f"sketch object too long ({len(obj_text)} > {MAX_SKETCH_CHARS} characters)")
    try:
        data = json.loads(obj_text)
    except (ValueError, RecursionError):
        try:
            with warnings.catch_warnings():  # model output: no SyntaxWarning noise on the console
                warnings.simplefilter("ignore", SyntaxWarning)
                data = ast.literal_eval(obj_text)
        except Exception as e:  # literal_eval raises many types (SyntaxError, MemoryError, ...)
            raise SketchError(f"sketch is neither JSON nor a Python literal: {type(e).__name__}") from None
    if not isinstance(data, dict):
        raise SketchError(f"sketch must be a dict of primitives, got {type(data).__name__}")
    return data


def _items(key: str, value, arity: int) -> list:
    """The list of primitives under `key`; a flat list of `arity` numbers counts as one."""
    if not isinstance(value, list | tuple):
        raise SketchError(f"{key}: expected a list of primitives, got {type(value).__name__}")
    if len(value) == arity and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        return [value]
    for i, item in enumerate(value):
        if not isinstance(item, list | tuple):
            raise SketchError(f"{key}[{i}]: expected a list of {arity} numbers, got {type(item).__name__}")
    return list(value)


def _check_numbers(key: str, items: list, arity: int) -> None:
    for i, item in enumerate(items):
        if len(item) != arity:
            raise SketchError(f"{key}[{i}]: expected {arity} numbers, got {len(item)}")
        for j, v in enumerate(item):
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise SketchError(f"{key}[{i}][{j}]: expected a number, got {type(v).__name__}")


def sketch_from_dict(data: dict) -> Sketch:
    """Build a `Sketch` from a decoded dict, with errors that name key and index."""
    fields: dict[str, list] = {name: [] for name in _FIELD.values()}
    rotations: list[Rotation] = []
    seen: dict[str, str] = {}
    for raw_key, value in data.items():
        if not isinstance(raw_key, str):
            raise SketchError(f"sketch keys must be strings, got {raw_key!r:.40}")
        key = _ALIASES.get(raw_key, raw_key)
        if key in seen:
            raise SketchError(f"{raw_key}: given twice (also as {seen[key]!r})")
        seen[key] = raw_key
        if key in _ARITY:
            items = _items(raw_key, value, _ARITY[key])
            _check_numbers(raw_key, items, _ARITY[key])
            fields[_FIELD[key]].extend(items)
        elif key.startswith("rotation_"):
            parts = key.split("_")
            if len(parts) != 3 or parts[1] not in ROTATION_AXES or parts[2] not in ROTATION_DIRECTIONS:
                raise SketchError(
                    f"{raw_key}: unknown rotation key; expected rotation_<{'|'.join(ROTATION_AXES)}>"
                    f"_<{'|'.join(ROTATION_DIRECTIONS)}>"
                )
            items = _items(raw_key, value, 2)
            _check_numbers(raw_key, items, 2)
            rotations.extend(Rotation(parts[1], parts[2], tuple(c)) for c in items)
        else:
            raise SketchError(
                f"{raw_key!r:.60}: unknown sketch key; expected one of "
                "bbox, point (points), star_point, arrow, jagged_arrow, rotation_<axis>_<dir>"
            )
    return Sketch(**fields, rotations=tuple(rotations))
