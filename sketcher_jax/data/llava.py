"""LLaVA-style conversation files (the format RoboPoint- and RoboBrain-style corpora ship in) as
reasoning-only text samples for stages 1 and 2.

A file is a JSON list (or JSON Lines, one record per line) of records

    {"id": "000123",                       optional; defaults to the record's index
     "image": "images/000123.jpg",         optional; a path or a list of paths, relative to `image_root`
     "conversations": [
        {"from": "human", "value": "<image>\\nPoint to the free space left of the mug."},
        {"from": "gpt",   "value": "[(0.41, 0.62), (0.44, 0.60)]"},
        ...]}

Turns alternate human ("human" / "user") and model ("gpt" / "assistant" / "model"), starting with a
human turn; a "system" turn may come first and is prepended to every question. Every model turn becomes
one `TextSample`: prompt = the human turn before it (with `<image>` placeholders removed), history =
the earlier (question, answer) pairs of the conversation as "question -> answer" lines, target = the
answer verbatim. At most `samples.NUM_IMAGES` images per record (the model's image slots).

Answers are kept verbatim, so their coordinate convention is the corpus's own: normalised [0, 1]
coordinates (RoboPoint) survive the pipeline's resize to the model's image size; pixel coordinates are
only meaningful if the images already have that size.

Bad input raises `LlavaFormatError` naming the file, the record (index and id) and the problem; images
that do not exist are reported when `check_images` is on.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from collections.abc import Iterator, Sequence
from typing import Any

HUMAN = ("human", "user")
MODEL = ("gpt", "assistant", "model")
SYSTEM = ("system",)
_IMAGE_TAG = re.compile(r"\s*<image>\s*")


class LlavaFormatError(ValueError):
    """A LLaVA JSON file or record that breaks the format."""


@dataclasses.dataclass(frozen=True)
class TextSample:
    """A reasoning-only sample: up to three images (file paths, encoded bytes or u8[H, W, 3] arrays),
    the question (`prompt`), earlier turns (`history`) and the text target.

    `kind` names what it trains ("grounding", "pointing", "vqa", ...); `source` where it came from."""

    prompt: str
    target: str
    images: tuple[Any, ...] = ()
    history: tuple[str, ...] = ()
    kind: str = "vqa"
    source: str = ""


@dataclasses.dataclass(frozen=True)
class LlavaRecord:
    id: str
    images: tuple[str, ...]
    turns: tuple[tuple[str, str], ...]  # (question, answer) pairs
    system: str = ""


def _load(path: str) -> list[Any]:
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except UnicodeDecodeError as e:
        raise LlavaFormatError(f"{path}: not UTF-8 text ({e})") from None
    stripped = text.lstrip()
    if not stripped:
        raise LlavaFormatError(f"{path}: empty file")
    if stripped[0] == "[":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise LlavaFormatError(
                f"{path}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}"
            ) from None
        return data
    records = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise LlavaFormatError(
                f"{path}: line {n} is not valid JSON ({e.msg}); expected a JSON list or one record per line"
            ) from None
    return records


def parse_record(rec: Any, index: int, where: str = "") -> LlavaRecord:
    """One JSON record -> `LlavaRecord`, or `LlavaFormatError` naming the problem."""
    rid = rec.get("id", index) if isinstance(rec, dict) else index
    at = f"{where}: record {index} (id {rid!r})" if where else f"record {index} (id {rid!r})"
    if not isinstance(rec, dict):
        raise LlavaFormatError(f"{at}: expected a JSON object, got {type(rec).__name__}")
    if "conversations" not in rec:
        raise LlavaFormatError(f"{at}: missing key 'conversations' (keys: {sorted(rec)})")
    conv = rec["conversations"]
    if not isinstance(conv, list) or not conv:
        raise LlavaFormatError(f"{at}: 'conversations' must be a non-empty list of turns")
    image = rec.get("image", rec.get("images"))
    if image is None:
        images: tuple[str, ...] = ()
    elif isinstance(image, str):
        images = (image,)
    elif isinstance(image, list) and all(isinstance(x, str) for x in image):
        images = tuple(image)
    else:
        raise LlavaFormatError(f"{at}: 'image' must be a path or a list of paths, got {image!r:.80}")
    from sketcher_jax.data.samples import NUM_IMAGES

    if len(images) > NUM_IMAGES:
        raise LlavaFormatError(f"{at}: {len(images)} images, the model has {NUM_IMAGES} image slots")
    system, turns, question = "", [], None
    for k, turn in enumerate(conv):
        if not isinstance(turn, dict) or "from" not in turn or "value" not in turn:
            raise LlavaFormatError(
                f"{at}: turn {k} must be an object with 'from' and 'value', got {turn!r:.80}"
            )
        who, value = str(turn["from"]).lower(), turn["value"]
        if not isinstance(value, str):
            raise LlavaFormatError(f"{at}: turn {k} 'value' must be a string, got {type(value).__name__}")
        if who in SYSTEM and k == 0:
            system = value.strip()
        elif who in HUMAN:
            if question is not None:
                raise LlavaFormatError(f"{at}: turn {k}: two human turns in a row (turns must alternate)")
            question = _IMAGE_TAG.sub(" ", value).strip()
        elif who in MODEL:
            if question is None:
                raise LlavaFormatError(f"{at}: turn {k}: a {who!r} turn without a human turn before it")
            if not value.strip():
                raise LlavaFormatError(f"{at}: turn {k}: empty answer")
            turns.append((question, value.strip()))
            question = None
        else:
            raise LlavaFormatError(
                f"{at}: turn {k}: unknown speaker {turn['from']!r} (expected one of {HUMAN + MODEL + SYSTEM})"
            )
    if not turns:
        raise LlavaFormatError(f"{at}: no answered question (a human turn followed by a gpt turn)")
    return LlavaRecord(id=str(rid), images=images, turns=tuple(turns), system=system)


def read_llava(path: str | os.PathLike) -> list[LlavaRecord]:
    """All records of a LLaVA JSON / JSONL file (see the module docstring)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no LLaVA JSON file at {path}")
    data = _load(path)
    if not isinstance(data, list):
        raise LlavaFormatError(f"{path}: expected a JSON list of records, got {type(data).__name__}")
    return [parse_record(rec, i, path) for i, rec in enumerate(data)]


def llava_samples(
    path: str | os.PathLike,
    *,
    image_root: str | os.PathLike | None = None,
    check_images: bool = True,
    kind: str = "vqa",
) -> Iterator[TextSample]:
    """`TextSample`s of a LLaVA file, one per answer; image paths are resolved against `image_root`
    (default: the file's directory)."""
    path = os.fspath(path)
    root = os.fspath(image_root) if image_root is not None else os.path.dirname(os.path.abspath(path))
    records = read_llava(path)
    if check_images:
        missing = [(r.id, p) for r in records for p in r.images if not os.path.isfile(os.path.join(root, p))]
        if missing:
            shown = ", ".join(f"{p} (id {i})" for i, p in missing[:5])
            raise LlavaFormatError(
                f"{path}: {len(missing)} image(s) not found under {root}: {shown}"
                + (" ..." if len(missing) > 5 else "")
            )
    name = os.path.basename(path)
    for r in records:
        images = tuple(os.path.join(root, p) for p in r.images)
        for k, (question, answer) in enumerate(r.turns):
            prompt = f"{r.system} {question}".strip() if r.system else question
            history = tuple(f"{q} -> {a}" for q, a in r.turns[:k])
            yield TextSample(
                prompt=" ".join(prompt.split()),
                target=answer,
                images=images,
                history=tuple(" ".join(h.split()) for h in history),
                kind=kind,
                source=f"{name}#{r.id}",
            )


def write_llava(path: str | os.PathLike, records: Sequence[dict[str, Any]]) -> None:
    """Writes records (dicts in the format above) as a LLaVA JSON list (for tests and exports)."""
    with open(path, "w", encoding="utf-8") as f:
        json.dump(list(records), f, indent=1)
