"""LLaVA-style JSON conversations -> reasoning-only text samples; malformed files give clear errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from sketcher_jax.data.llava import LlavaFormatError, llava_samples, read_llava, write_llava


def _records():
    return [
        {
            "id": "a1",
            "image": "img/a.png",
            "conversations": [
                {"from": "human", "value": "<image>\nPoint to the mug."},
                {"from": "gpt", "value": "[(0.25, 0.5)]"},
                {"from": "human", "value": "And the plate?"},
                {"from": "gpt", "value": "[(0.75, 0.5)]"},
            ],
        },
        {
            "conversations": [
                {"from": "system", "value": "You are a robot."},
                {"from": "user", "value": "What is next?"},
                {"from": "assistant", "value": "Pick up the cube."},
            ]
        },
    ]


@pytest.fixture
def corpus_dir(tmp_path):
    (tmp_path / "img").mkdir()
    cv2.imwrite(str(tmp_path / "img" / "a.png"), np.full((20, 30, 3), 7, np.uint8))
    write_llava(tmp_path / "data.json", _records())
    return tmp_path


def test_reads_json_and_jsonl(corpus_dir):
    samples = list(llava_samples(corpus_dir / "data.json"))
    assert [s.target for s in samples] == ["[(0.25, 0.5)]", "[(0.75, 0.5)]", "Pick up the cube."]
    first, second, third = samples
    assert first.prompt == "Point to the mug." and first.history == ()
    assert first.images == (str(corpus_dir / "img" / "a.png"),)
    assert second.history == ("Point to the mug. -> [(0.25, 0.5)]",) and second.prompt == "And the plate?"
    assert third.prompt == "You are a robot. What is next?" and third.images == ()
    assert first.source == "data.json#a1" and third.source == "data.json#1"
    lines = "\n".join(json.dumps(r) for r in _records())
    (corpus_dir / "data.jsonl").write_text(lines + "\n")
    strip = lambda ss: [(s.prompt, s.target, s.images, s.history) for s in ss]  # noqa: E731
    assert strip(llava_samples(corpus_dir / "data.jsonl")) == strip(samples)
    assert len(read_llava(corpus_dir / "data.json")) == 2


@pytest.mark.parametrize(
    "record, message",
    [
        ({"image": "img/a.png"}, r"record 0 \(id 0\): missing key 'conversations'"),
        ({"conversations": []}, "non-empty list"),
        ({"conversations": [{"from": "gpt", "value": "x"}]}, "without a human turn before it"),
        ({"conversations": [{"from": "human", "value": "q"}, {"from": "human", "value": "q"}]}, "two human"),
        ({"conversations": [{"from": "human", "value": "q"}]}, "no answered question"),
        ({"conversations": [{"from": "robot", "value": "q"}]}, "unknown speaker 'robot'"),
        ({"conversations": [{"from": "human"}]}, "turn 0 must be an object with 'from' and 'value'"),
        ({"conversations": [{"from": "human", "value": 3}]}, "'value' must be a string"),
        ({"image": 5, "conversations": [{"from": "human", "value": "q"}]}, "'image' must be a path"),
        ({"image": ["a", "b", "c", "d"], "conversations": [{"from": "human", "value": "q"}]}, "4 images"),
        ("just a string", "expected a JSON object"),
    ],
)
def test_malformed_records(tmp_path, record, message):
    write_llava(tmp_path / "bad.json", [record])
    with pytest.raises(LlavaFormatError, match=message) as e:
        list(llava_samples(tmp_path / "bad.json", check_images=False))
    assert "bad.json" in str(e.value)


def test_malformed_files(tmp_path, corpus_dir):
    (tmp_path / "broken.json").write_text('[{"conversations": [}]')
    with pytest.raises(LlavaFormatError, match="invalid JSON at line 1"):
        read_llava(tmp_path / "broken.json")
    (tmp_path / "obj.json").write_text("[]")
    assert read_llava(tmp_path / "obj.json") == []
    (tmp_path / "lines.jsonl").write_text('{"conversations": []}\nnot json\n')
    with pytest.raises(LlavaFormatError, match="line 2 is not valid JSON"):
        read_llava(tmp_path / "lines.jsonl")
    (tmp_path / "empty.json").write_text("  ")
    with pytest.raises(LlavaFormatError, match="empty file"):
        read_llava(tmp_path / "empty.json")
    with pytest.raises(FileNotFoundError):
        read_llava(tmp_path / "nope.json")
    recs = _records()
    recs[0]["image"] = "img/missing.png"
    write_llava(corpus_dir / "missing.json", recs)
    with pytest.raises(LlavaFormatError, match=r"1 image\(s\) not found.*img/missing.png \(id a1\)"):
        list(llava_samples(corpus_dir / "missing.json"))
