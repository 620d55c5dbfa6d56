"""The editor's server side without a browser: LiveEditor (approval, timeout, bad sketches), the
annotation store (validation, atomic save, other episodes untouched) and the page's JSON messages."""

import asyncio
import json
import threading
import time

import numpy as np
import pytest

from sketcher_jax.data.episodes import EpisodeReader
from sketcher_jax.editor import AnnotationError, AnnotationStore, EditorApp, LiveEditor, page_html
from sketcher_jax.sketch import Sketch, SketchError, SketchSpec
from tests.editor._helpers import make_dataset, scene

PROPOSED = Sketch(boxes=((10, 10, 30, 30),), points=((20, 20),))
OBS = {"base_rgb": scene(), "instruction": "stack", "proposed_subtask": "pick red", "session": 3, "step": 7}


def run_agent_call(live, sketch=PROPOSED):
    out = {}
    t = threading.Thread(target=lambda: out.update(result=live(0, OBS, sketch)))
    t.start()
    for _ in range(200):
        if live.pending():
            break
        time.sleep(0.01)
    return t, out


def test_live_editor_approval_edit_and_errors():
    live = LiveEditor(approve_after=None, spec=SketchSpec(max_boxes=2))
    events = []
    live.subscribe(lambda e, p: events.append((e, p.id)))
    t, out = run_agent_call(live)
    (p,) = live.pending()
    assert (p.width, p.height, p.subtask, p.session, p.step) == (64, 64, "pick red", 3, 7)
    with pytest.raises(SketchError, match=r"bbox\[0\]: x2=70 outside the image"):
        live.approve(p.id, {"bbox": [[10, 10, 70, 30]]})
    with pytest.raises(SketchError, match="bbox"):
        live.approve(p.id, {"bbox": [[1, 1, 2, 2]] * 3})  # beyond the spec's counts
    with pytest.raises(SketchError, match="must be a map"):
        live.approve(p.id, [[1, 2]])
    with pytest.raises(KeyError, match="not pending"):
        live.approve(p.id + 1)
    assert t.is_alive()  # bad answers leave the proposal pending
    edited = live.approve(p.id, {"bbox": [[12, 10, 30, 31]], "point": [[20, 20]]}, "  pick  the red one ")
    t.join(5)
    assert out["result"] == (edited, "pick the red one") and edited == PROPOSED.replace(
        boxes=((12, 10, 30, 31),)
    )
    assert events == [("proposal", 1), ("resolved", 1)] and live.resolved[0].resolved_by == "person"
    with pytest.raises(KeyError, match="not pending"):
        live.approve(p.id)


def test_live_editor_approves_unchanged_after_the_timeout():
    live = LiveEditor(approve_after=0.05)
    assert live(0, OBS, PROPOSED) == (PROPOSED, None)
    assert live.resolved[0].resolved_by == "timeout" and not live.pending()
    with pytest.raises(ValueError, match="approve_after"):
        LiveEditor(approve_after=-1)


@pytest.fixture
def store(tmp_path):
    return AnnotationStore(make_dataset(tmp_path / "data", episodes=2, steps=10))


def subtask(start, end, text="pick it", sketch=None, **kw):
    return {"start": start, "end": end, "text": text, "sketch": sketch or {"bbox": [[1, 2, 30, 40]]}, **kw}


def test_annotation_store_saves_atomically_and_keeps_the_rest(store):
    before = EpisodeReader(store.path)
    other = before[0]
    assert store.summary()["num_episodes"] == 2 and store.episode(1)["annotation"]["subtasks"] == []
    assert store.frame(1, 9).shape == (64, 64, 3)
    ann = store.save(
        1, {"subtasks": [subtask(0, 4), subtask(4, 10, "place it", keyframe=6)], "scene_changes": [5]}
    )
    assert [s.keyframe_step for s in ann.subtasks] == [0, 6] and ann.scene_changes == (5,)
    after = EpisodeReader(store.path)
    assert after[1].annotation == ann and after[0].annotation is None
    np.testing.assert_array_equal(after[0].base_rgb, other.base_rgb)
    assert after.info["name"] == "editor-test" and len(after.info["files"]) == 2  # shard size kept
    assert after.info["episodes"][1]["reasoning_steps"] == [0, 4, 5]
    assert store.episode(1)["annotation"]["subtasks"][1]["sketch"] == '{"bbox": [[1, 2, 30, 40]]}'
    # Sketches may also come as text (canonical JSON or anything `sketch.parse` reads).
    store.save(0, {"subtasks": [subtask(2, 3, sketch='{"point": [[5, 6]]}')]})
    assert EpisodeReader(store.path)[0].annotation.subtasks[0].sketch == '{"point": [[5, 6]]}'


@pytest.mark.parametrize(
    "subtasks, match",
    [
        ([subtask(0, 4), subtask(3, 10)], "starts at 3 before subtask 0 ends"),
        ([subtask(0, 11)], r"range \[0, 11\) not inside"),
        ([subtask(0, 4, text="  ")], "empty text"),
        ([subtask(0, 4, sketch={"bbox": [[1, 2, 90, 40]]})], r"subtask 0: sketch: bbox\[0\]: x2=90 outside"),
        ([subtask(0, 4, sketch={"bbox": [[30, 2, 10, 40]]})], "x1=30 must be < x2=10"),
        ([subtask(0, 4, sketch={"arrows": [[1, 2, 3, 4]]})], "subtask 0: sketch"),
        ([subtask(0, 4, keyframe=12)], "keyframe 12 outside"),
        ([{"start": 0, "text": "x", "sketch": {}}], "subtask 0: KeyError"),
        (["nope"], "subtask 0: expected a map"),
    ],
)
def test_annotation_store_refuses_bad_annotations(store, subtasks, match):
    with pytest.raises(AnnotationError, match=match):
        store.save(1, {"subtasks": subtasks})
    assert EpisodeReader(store.path)[1].annotation is None  # nothing written


def test_annotation_store_range_errors(store):
    with pytest.raises(AnnotationError, match="episode 5 out of range"):
        store.episode(5)
    with pytest.raises(AnnotationError, match="step 10 out of range"):
        store.frame(0, 10)


def test_page_messages(store):
    app = EditorApp(live=LiveEditor(approve_after=None), dataset=store.path)

    def reply(msg):
        return asyncio.run(app._reply(msg if isinstance(msg, str | bytes) else json.dumps(msg)))

    hello = reply({"op": "hello"})
    assert (
        hello["modes"] == ["live", "annotate"]
        and hello["pending"] == []
        and hello["dataset"]["num_episodes"] == 2
    )
    frame = reply({"op": "frame", "episode": 0, "step": 2})
    assert frame["image"].startswith("data:image/png;base64,")
    assert reply({"op": "episode", "episode": 1})["num_steps"] == 10
    saved = reply({"op": "save", "episode": 1, "annotation": {"subtasks": [subtask(0, 3)]}})
    assert saved["op"] == "saved" and saved["annotation"]["subtasks"][0]["end"] == 3
    for msg, match in [
        ("{not json", "malformed JSON"),
        (b"\x00", "expected a JSON text message"),
        ([1], "JSON object"),
        ({"op": "dance"}, "unknown op 'dance'"),
        ({"op": "frame", "episode": "0", "step": 1}, "'episode' must be an integer"),
        ({"op": "frame", "episode": 0, "step": 99}, "step 99 out of range"),
        ({"op": "approve", "id": 4}, "proposal 4 is not pending"),
        ({"op": "save", "episode": 1, "annotation": {"subtasks": [subtask(0, 3, text="")]}}, "empty text"),
    ]:
        r = reply(msg)
        assert r["op"] == "error" and match in r["message"], (msg, r)
    assert "<canvas" in page_html() and app.http("/") is not None and app.http("/etc/passwd") is None
    with pytest.raises(ValueError, match="needs a live agent"):
        EditorApp()
    annotate_only = EditorApp(dataset=store.path)
    assert asyncio.run(annotate_only._reply(json.dumps({"op": "approve", "id": 1})))["message"] == (
        "this editor has no live mode"
    )
