"""Episode schema, RLDS conversion, atomic array_record storage and corrupt-dataset errors."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest

from sketcher_jax.data import (
    Annotation,
    DatasetError,
    DatasetNotFoundError,
    Episode,
    EpisodeReader,
    merge_datasets,
    read_info,
    write_dataset,
)
from sketcher_jax.data.episodes import Replan
from tests.data import _synthetic as S

ARRAYS = ("base_rgb", "wrist_rgb", "state", "action", "is_first", "is_last")


def assert_same(a: Episode, b: Episode) -> None:
    for k in ARRAYS:
        x, y = getattr(a, k), getattr(b, k)
        assert x.dtype == y.dtype and np.array_equal(x, y), k
    assert a.language_instruction == b.language_instruction
    assert a.annotation == b.annotation


def test_rlds_and_bytes_round_trip():
    ep = S.episode()
    d = ep.to_rlds()
    assert set(d["steps"]["observation"]) == {"base_rgb", "wrist_rgb", "state"}
    assert isinstance(d["annotation"], str) and json.loads(d["annotation"])["scene_changes"] == [20]
    assert_same(Episode.from_rlds(d), ep)
    assert_same(Episode.from_bytes(ep.to_bytes()), ep)
    assert ep.is_first[0] and not ep.is_first[1:].any() and ep.is_last[-1] and ep.is_last.sum() == 1
    # per-step list form with bytes strings (as TFDS yields them); extra keys ignored
    steps = [
        {
            "observation": {k: d["steps"]["observation"][k][t] for k in ("base_rgb", "wrist_rgb", "state")},
            **{k: d["steps"][k][t] for k in ("action", "is_first", "is_last")},
            "reward": 0.0,
        }
        for t in range(ep.num_steps)
    ]
    tf_like = {"steps": steps, "language_instruction": ep.language_instruction.encode(), "annotation": b""}
    back = Episode.from_rlds(tf_like)
    assert back.annotation is None and np.array_equal(back.base_rgb, ep.base_rgb)


def test_schema_errors():
    ep = S.episode(annotated=False)
    with pytest.raises(DatasetError, match="uint8"):
        ep.replace(base_rgb=ep.base_rgb.astype(np.float32))
    with pytest.raises(DatasetError, match="steps"):
        ep.replace(action=ep.action[:-1])
    bad = S.ground_truth().subtasks[0].__class__(start=5, end=40, text="x", sketch="{}")
    with pytest.raises(DatasetError, match="range"):
        ep.replace(annotation=Annotation(subtasks=(bad,)))
    with pytest.raises(DatasetError, match="sketch"):
        ep.replace(annotation=Annotation(subtasks=(bad.__class__(0, 3, "x", "{'bbox': 1}"),)))
    with pytest.raises(DatasetError, match="malformed"):
        Annotation.from_json("{not json")


def test_replans_round_trip_and_older_annotations_still_read():
    """Re-plans (the plan at a scene change) survive JSON, bytes and RLDS; an annotation written before
    they existed (no "replans" key) reads as one without re-plans; bad re-plans name the problem."""
    ann = S.ground_truth()
    replan = Replan(20, '{"bbox": [[1, 2, 5, 6]]}', temporal="It moved.", spatial="The box is new.")
    ep = S.episode().replace(annotation=dataclasses.replace(ann, replans=(replan,)))
    assert ep.annotation.replan_at(20) == replan and ep.annotation.replan_at(13) is None
    assert Annotation.from_json(ep.annotation.to_json()) == ep.annotation
    assert_same(Episode.from_bytes(ep.to_bytes()), ep)
    assert_same(Episode.from_rlds(ep.to_rlds()), ep)
    old = json.dumps({"subtasks": [s.to_dict() for s in ann.subtasks], "scene_changes": [20]})
    assert Annotation.from_json(old) == ann and ann.replans == ()
    for bad, match in (
        (dataclasses.replace(replan, step=21), "re-plan at step 21 is not a scene change"),
        (dataclasses.replace(replan, step=13), "a subtask starts there"),
        (dataclasses.replace(replan, sketch="{'bbox': 1}"), "re-plan at step 20: bad sketch"),
        (dataclasses.replace(replan, spatial="two\nlines"), "spatial must be a single line"),
    ):
        changes = (13, 20) if bad.step == 13 else (20,)
        with pytest.raises(DatasetError, match=match):
            ep.replace(annotation=Annotation(ann.subtasks, scene_changes=changes, replans=(bad,)))
    with pytest.raises(DatasetError, match="two re-plans at one step"):
        ep.replace(annotation=dataclasses.replace(ann, replans=(replan, replan)))


def test_write_read(tmp_path):
    eps = [S.episode(i, annotated=i != 1) for i in range(5)]
    path = tmp_path / "ds"
    info = write_dataset(path, eps, episodes_per_shard=2)
    assert info["num_episodes"] == 5 and info["num_steps"] == 5 * S.T and len(info["files"]) == 3
    assert sorted(os.listdir(path)) == sorted([*info["files"], "dataset_info.json", "norm_stats.json"])
    assert not [p for p in os.listdir(tmp_path) if p != "ds"]  # no temporary leftovers
    reader = EpisodeReader(path)
    assert len(reader) == 5 and reader.episode_lengths == [S.T] * 5
    for i in (4, 0, 2, 1, -1):  # random access
        assert_same(reader[i], eps[i])
    assert (
        info["episodes"][0]["reasoning_steps"] == [0, 13, 20] and info["episodes"][1]["reasoning_steps"] == []
    )
    stats = reader.norm_stats()
    np.testing.assert_allclose(
        stats.action.mean, np.concatenate([e.action for e in eps]).astype(np.float64).mean(0), atol=1e-9
    )
    assert read_info(path)["features"]["base_rgb"] == {"shape": [S.SIZE, S.SIZE, 3], "dtype": "uint8"}
    with pytest.raises(IndexError):
        reader[5]


def test_merge_datasets_links_shards_and_matches_write_dataset(tmp_path):
    eps = [S.episode(i, annotated=i != 1) for i in range(5)]
    write_dataset(tmp_path / "a", eps[:3], episodes_per_shard=2)
    write_dataset(tmp_path / "b", eps[3:])
    info = merge_datasets(tmp_path / "m", [tmp_path / "a", tmp_path / "b"], name="ab")
    ref = write_dataset(tmp_path / "ref", eps)
    assert info["num_episodes"] == 5 and len(info["files"]) == 3 and info["name"] == "ab"
    assert [e["shard"] for e in info["episodes"]] == [0, 0, 1, 2, 2]
    reader = EpisodeReader(tmp_path / "m")  # every record checked against its crc32
    for i in range(5):
        assert_same(reader[i], eps[i])
    assert [e["reasoning_steps"] for e in info["episodes"]] == [e["reasoning_steps"] for e in ref["episodes"]]
    assert reader.norm_stats().to_dict() == EpisodeReader(tmp_path / "ref").norm_stats().to_dict()
    linked = os.stat(tmp_path / "m" / info["files"][2]).st_ino
    assert linked == os.stat(tmp_path / "b" / read_info(tmp_path / "b")["files"][0]).st_ino  # not a copy
    with pytest.raises(FileExistsError):
        merge_datasets(tmp_path / "m", [tmp_path / "a"])
    other = dataclasses.replace(eps[0], base_rgb=eps[0].base_rgb[:, :4], wrist_rgb=eps[0].wrist_rgb[:, :4])
    write_dataset(tmp_path / "c", [other])
    with pytest.raises(DatasetError, match="features"):
        merge_datasets(tmp_path / "bad", [tmp_path / "a", tmp_path / "c"])
    assert not (tmp_path / "bad").exists()


def test_atomic_write(tmp_path):
    path = tmp_path / "ds"
    write_dataset(path, [S.episode(0)])
    with pytest.raises(FileExistsError):
        write_dataset(path, [S.episode(1)])

    def failing():
        yield S.episode(1)
        raise RuntimeError("simulator crashed")

    with pytest.raises(RuntimeError, match="crashed"):
        write_dataset(path, failing(), overwrite=True)
    assert os.listdir(tmp_path) == ["ds"]  # the old dataset is intact, no temporary dir left
    assert_same(EpisodeReader(path)[0], S.episode(0))
    with pytest.raises(RuntimeError):
        write_dataset(tmp_path / "new", failing())
    assert not (tmp_path / "new").exists()
    with pytest.raises(DatasetError, match="features"):
        write_dataset(tmp_path / "mixed", [S.episode(0), S.episode(0).replace(state=np.zeros((S.T, 2)))])
    write_dataset(path, [S.episode(1), S.episode(2)], overwrite=True)
    assert len(EpisodeReader(path)) == 2 and os.listdir(tmp_path) == ["ds"]


def test_corrupt_and_missing(tmp_path):
    with pytest.raises(DatasetNotFoundError, match="does not exist"):
        EpisodeReader(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetNotFoundError, match="dataset_info.json"):
        EpisodeReader(tmp_path / "empty")
    with pytest.raises(FileNotFoundError):  # also a FileNotFoundError
        EpisodeReader(tmp_path / "empty")

    path = tmp_path / "ds"
    info = write_dataset(path, [S.episode(i) for i in range(2)])
    shard = path / info["files"][0]
    good = shard.read_bytes()

    # flipped byte inside a record: array_record does not notice, the crc32 check does
    data = bytearray(good)
    data[200] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="corrupt|decode"):
        EpisodeReader(path)[0]

    # a record that reads fine but is not the one indexed: the crc32 check
    shard.write_bytes(good)
    tampered = json.loads((path / "dataset_info.json").read_text())
    tampered["episodes"][1]["crc32"] ^= 1
    (path / "dataset_info.json").write_text(json.dumps(tampered))
    with pytest.raises(DatasetError, match="crc32"):
        EpisodeReader(path)[1]
    assert_same(EpisodeReader(path, verify=False)[1], S.episode(1))
    (path / "dataset_info.json").write_text(json.dumps(info))

    shard.write_bytes(good[: len(good) // 2])  # truncated
    with pytest.raises(DatasetError):
        r = EpisodeReader(path)
        r[0], r[1]

    shard.write_bytes(b"garbage")
    with pytest.raises(DatasetError, match="cannot open|records"):
        EpisodeReader(path)

    shard.unlink()
    with pytest.raises(DatasetError, match="missing"):
        EpisodeReader(path)

    shard.write_bytes(good)
    assert_same(EpisodeReader(path)[1], S.episode(1))
    (path / "dataset_info.json").write_text('{"format": "sketcher-episodes", "vers')
    with pytest.raises(DatasetError, match="not valid JSON"):
        EpisodeReader(path)
