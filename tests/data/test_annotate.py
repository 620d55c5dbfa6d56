"""Automatic annotation: gripper boundaries, moved object, sketch, seeded reasoning, comparison."""

from __future__ import annotations

import numpy as np
import pytest

from sketcher_jax.data import (
    GripperConfig,
    annotate,
    compare_annotations,
    compare_sketches,
    segment_by_gripper,
)
from sketcher_jax.data.annotate import boxes_from_masks, centroids, gripper_closed, moved_object
from sketcher_jax.sketch import Sketch, parse, to_arrays
from tests.data import _synthetic as S


def test_boundaries_from_gripper():
    actions = S.episode(annotated=False).action
    assert segment_by_gripper(actions) == list(S.BOUNDS)  # glitches debounced, trailing retreat merged
    closed = gripper_closed(actions)
    assert closed[5:12].all() and not closed[:5].any() and not closed[12:17].any()
    # without debouncing the one-step glitches split the episode
    raw = segment_by_gripper(actions, GripperConfig(min_run=1))
    assert len(raw) > 2
    # grasps split too; a different dim, threshold and polarity
    both = segment_by_gripper(actions, GripperConfig(split="both"))
    assert both == [(0, 5), (5, 13), (13, 17), (17, 25), (25, 30)]
    flipped = np.stack([0.5 - 0.5 * actions[:, -1], actions[:, 0]], 1)  # 0 = closed, 1 = open
    assert segment_by_gripper(flipped, GripperConfig(index=0, threshold=0.5, closed_above=False)) == list(
        S.BOUNDS
    )


def test_moved_object_from_masks_and_boxes():
    m = S.masks()
    boxes = boxes_from_masks(m)
    np.testing.assert_allclose(centroids(masks=m), centroids(boxes=boxes))
    np.testing.assert_allclose(centroids(masks=m)[0, 0], np.array(S.PATHS[0][0]) + 0.5)
    for k, (a, b) in enumerate(S.BOUNDS):
        assert moved_object(centroids(masks=m), a, b)[0] == k
    hidden = boxes.copy()
    hidden[:3, 0] = np.nan  # not visible at the start: first visible step is used
    assert moved_object(centroids(boxes=hidden), 0, 13)[0] == 0


def test_annotate_recovers_ground_truth():
    ep = S.episode(annotated=False)
    ann = annotate(ep, S.OBJECTS, masks=S.masks(), scene_changes=(20,), seed=3)
    ann.check(ep.num_steps)
    gt = S.ground_truth()
    assert [(s.start, s.end) for s in ann.subtasks] == list(S.BOUNDS)
    scores = compare_annotations(ann, gt)
    assert scores["boundary_error"] == 0 and scores["box_iou"] == 1.0
    assert scores["point_error"] <= 1.0 and scores["star_error"] <= 1.0
    for k, s in enumerate(ann.subtasks):
        label = S.OBJECTS[k].label
        assert label in s.text and label in s.temporal and label in s.spatial
        assert ep.language_instruction in s.temporal
        sk = parse(s.sketch)
        assert sk.counts() == {
            "bbox": 1,
            "point": 1,
            "star_point": 1,
            "arrow": 1,
            "jagged_arrow": 0,
            "rotation": 0,
        }
        arrays = to_arrays(sk, width=S.SIZE, height=S.SIZE)
        assert arrays.arrow_anchor[0].tolist() == [0, arrays.spec.max_points]  # anchored to point, star
    assert (
        "Nothing" in ann.subtasks[0].temporal
        or "not completed" in ann.subtasks[0].temporal
        or ("beginning" in ann.subtasks[0].temporal)
    )
    assert ann.subtasks[0].text in ann.subtasks[1].temporal  # names the last completed subtask
    # deterministic for a seed, paraphrases vary with it
    assert annotate(ep, S.OBJECTS, masks=S.masks(), scene_changes=(20,), seed=3) == ann
    texts = {
        annotate(ep, S.OBJECTS, boxes=boxes_from_masks(S.masks()), seed=s).subtasks[1].temporal
        for s in range(8)
    }
    assert len(texts) > 1
    given = annotate(ep, S.OBJECTS, masks=S.masks(), subtask_texts=["a", "b"])
    assert [s.text for s in given.subtasks] == ["a", "b"]
    with pytest.raises(ValueError, match="texts"):
        annotate(ep, S.OBJECTS, masks=S.masks(), subtask_texts=["a"])


def test_compare_sketches():
    gt = S.gt_sketch(0)
    assert compare_sketches(gt, gt).box_iou == 1.0 and compare_sketches(gt, gt).point_error == 0.0
    moved = Sketch(boxes=((6, 6, 11, 16),), points=((11.5, 12.5),), star_points=gt.star_points)
    c = compare_sketches(moved, gt)
    assert c.box_iou == pytest.approx(0.5) and c.point_error == pytest.approx(5.0) and c.star_error == 0
    assert not c.same_counts
    assert compare_sketches(Sketch(), gt).box_iou == 0.0 and np.isnan(
        compare_sketches(Sketch(), gt).point_error
    )
