"""Vision pre-training (stage 0): located-object frames from annotations, a tower that learns to point at
the named object, and an export that `train.main` starts from."""

import dataclasses
import os
import subprocess
import sys
import threading
from pathlib import Path

import jax
import numpy as np
import pytest

from configs import stage1
from sketcher_jax import checkpoints
from sketcher_jax.data import write_dataset
from tests.data import _synthetic as synthetic
from train.model import make_model
from train.pretrain_vision import SKETCH_BOX, SKETCH_GOAL, grounding_frames, patch_index, pretrain_vision

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "synthetic"
    write_dataset(path, [synthetic.episode(i) for i in range(4)])
    return path


@pytest.fixture(scope="module")
def model():
    return make_model(stage1.get_config("tiny"))[1]


def test_frames_are_the_named_objects_box_centres(dataset, model):
    S = model.config.vision.image_size
    f = grounding_frames(dataset, S, frames=3, sketch=False)
    assert f.labels == ("blue bowl", "red cube")  # "move the red cube", "move the blue bowl"
    assert f.images.shape == (4 * 2 * 3, S, S, 3) and f.images.dtype == np.uint8
    scale = S / synthetic.SIZE
    for k, label in enumerate(("red cube", "blue bowl")):
        x1, y1, x2, y2 = synthetic.gt_sketch(k).boxes[0]
        rows = f.query == f.labels.index(label)
        np.testing.assert_allclose(f.centre[rows], [[(x1 + x2) / 2 * scale, (y1 + y2) / 2 * scale]] * 12)
    train_i, test_i = f.split(held_out=1)
    assert set(f.episode[test_i]) == {3} and set(f.episode[train_i]) == {0, 1, 2}


def test_sketch_drawn_frames_ask_for_the_object_and_the_sketchs_box_and_goal(dataset, model):
    """Each plain frame gets a twin with the subtask's sketch drawn in the model's sketch-image style (red,
    2 px) and three targets on it: the named object, the box (same centre, no colour word) and the star."""
    S = model.config.vision.image_size
    f = grounding_frames(dataset, S, frames=3)
    assert f.labels == ("blue bowl", "red cube", SKETCH_BOX, SKETCH_GOAL)
    assert f.images.shape == (2 * 24, S, S, 3) and len(f.query) == 24 + 3 * 24
    assert f.drawn.sum() == 3 * 24 and set(f.image[f.drawn]) == set(range(len(f.images))) - set(
        f.image[~f.drawn]
    )
    scale = S / synthetic.SIZE
    for k in range(2):  # subtask k of every episode: its sketch box / star in the model's pixel frame
        sk = synthetic.gt_sketch(k)
        x1, y1, x2, y2 = sk.boxes[0]
        obj = f.query == f.labels.index(("red cube", "blue bowl")[k])
        box = (f.query == f.labels.index(SKETCH_BOX)) & np.isin(f.image, f.image[obj & f.drawn])
        goal = (f.query == f.labels.index(SKETCH_GOAL)) & np.isin(f.image, f.image[obj & f.drawn])
        np.testing.assert_allclose(f.centre[box], [[(x1 + x2) / 2 * scale, (y1 + y2) / 2 * scale]] * 12)
        np.testing.assert_allclose(f.centre[goal], [[v * scale for v in sk.star_points[0]]] * 12, atol=0.05)
    for row in np.flatnonzero(f.drawn & (f.query == f.labels.index(SKETCH_BOX))):
        drawn, twin = f.images[f.image[row]], f.images[f.image[row] - 3]  # a subtask's 3 plain frames first
        changed = (drawn != twin).any(-1)
        assert changed.any() and (drawn[changed] == [255, 0, 0]).all(-1).any()  # covered pixels: pure red
    train_i, test_i = f.split(held_out=1)
    assert set(f.kind(test_i, "sketch")) | set(f.kind(test_i, "object")) < set(test_i)  # drawn object rows
    assert not f.drawn[f.kind(train_i, "object")].any()
    assert set(f.query[f.kind(train_i, "sketch")]) == {
        f.labels.index(SKETCH_BOX),
        f.labels.index(SKETCH_GOAL),
    }


def test_tower_learns_to_point_and_keeps_the_model_tree(dataset, model):
    f = grounding_frames(dataset, model.config.vision.image_size, frames=3)
    init = jax.device_get(model.init(jax.random.key(0))["img"])
    tower, rows = pretrain_vision(
        model, f, init, steps=300, batch_size=8, lr=3e-3, held_out=1, log=lambda _: 0
    )
    assert jax.tree.structure(tower) == jax.tree.structure(init)
    for a, b in zip(jax.tree.leaves(tower), jax.tree.leaves(init), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(tower), jax.tree.leaves(init)))
    train_i, test_i = f.split(held_out=1)
    for key, rows_of in (
        ("train_px", f.kind(train_i, "object")),
        ("sketch_held_out_px", f.kind(test_i, "sketch")),
    ):
        mean_guess = np.abs(f.centre[rows_of] - f.centre[rows_of].mean(0)).mean()
        assert rows[-1][key] < 0.5 * mean_guess, (key, rows, mean_guess)
    assert [r["step"] for r in rows] == list(range(30, 301, 30))


def test_patch_index_is_row_major_like_the_tower_tokens():
    centre = np.array([[0.0, 0.0], [15.9, 0.0], [16.0, 0.0], [0.0, 16.0], [63.9, 63.9], [70.0, -3.0]])
    np.testing.assert_array_equal(patch_index(centre, 64, 16), [0, 0, 1, 4, 15, 3])  # clipped to the grid


def test_a_stop_ends_the_updates_with_a_last_row(dataset, model):
    """A signal (here the event it sets) ends stage 0 after the current update, with the row of that step
    logged, so the CLI exports the tower as it is instead of losing it to a time limit."""
    f = grounding_frames(dataset, model.config.vision.image_size, frames=3)
    init = jax.device_get(model.init(jax.random.key(0))["img"])
    stop, lines = threading.Event(), []
    stop.set()
    _, rows = pretrain_vision(
        model, f, init, steps=1000, batch_size=8, held_out=1, stop=stop, log=lines.append
    )
    assert [r["step"] for r in rows] == [1]
    assert "stopped by a signal after 1 of 1000 steps" in lines[-1]


def _cli(*args):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    cmd = [sys.executable, "-m", "train.pretrain_vision", "--config", "configs/stage1.py:tiny", *args]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


def test_cli_writes_an_export_train_main_starts_from(dataset, model, tmp_path):
    """Every group but `img` is exactly the fresh init `train.main` makes (seed 0), so the export only
    adds the pre-trained tower."""
    out = tmp_path / "export"
    proc = _cli(f"--data={dataset}", f"--out={out}", "--steps=4", "--batch=8", "--held_out=1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    params, mcfg, meta = checkpoints.load_export(out)
    assert mcfg == model.config and meta["extra"]["pretrain_vision"]["labels"] == [
        "blue bowl",
        "red cube",
        SKETCH_BOX,
        SKETCH_GOAL,
    ]
    fresh = jax.device_get(model.init(jax.random.key(stage1.get_config("tiny").seed)))
    for group in fresh:
        same = all(
            np.array_equal(a, b)
            for a, b in zip(jax.tree.leaves(params[group]), jax.tree.leaves(fresh[group]), strict=True)
        )
        assert same == (group != "img"), group


def test_cli_errors_name_the_problem(tmp_path):
    missing = _cli(f"--data={tmp_path / 'nope'}", f"--out={tmp_path / 'o'}")
    assert missing.returncode == 2 and "Traceback" not in missing.stderr
    assert str(tmp_path / "nope") in missing.stderr
    plain = tmp_path / "plain"
    write_dataset(plain, [synthetic.episode(0, annotated=False)])
    unannotated = _cli(f"--data={plain}", f"--out={tmp_path / 'o'}")
    assert unannotated.returncode == 2 and "Traceback" not in unannotated.stderr
    assert "no subtask both names an object" in unannotated.stderr


def test_a_second_box_is_asked_for_by_the_second_named_object(tmp_path, model):
    """A two-box sketch (the moved object, then the one the goal is placed against) with a text naming both:
    each frame asks for both objects, each at its own box's centre."""
    ref = (20.0, 4.0, 26.0, 10.0)
    episodes = []
    for i in range(2):
        ep = synthetic.episode(i)
        sub = ep.annotation.subtasks[0]
        sk = synthetic.gt_sketch(0)
        sub = dataclasses.replace(
            sub,
            text="move the red cube left of the blue bowl",
            sketch=dataclasses.replace(sk, boxes=(*sk.boxes, ref)).to_json(),
        )
        episodes.append(ep.replace(annotation=dataclasses.replace(ep.annotation, subtasks=(sub,))))
    write_dataset(tmp_path / "two", episodes)
    S = model.config.vision.image_size
    f = grounding_frames(tmp_path / "two", S, frames=3, sketch=False)
    assert f.labels == ("blue bowl", "red cube") and len(f.query) == 2 * 2 * 3
    scale = S / synthetic.SIZE
    x1, y1, x2, y2 = synthetic.gt_sketch(0).boxes[0]
    for label, (a, b, c, d) in (("red cube", (x1, y1, x2, y2)), ("blue bowl", ref)):
        rows = f.query == f.labels.index(label)
        np.testing.assert_allclose(f.centre[rows], [[(a + c) / 2 * scale, (b + d) / 2 * scale]] * 6)
    assert (f.image[f.query == 0] == f.image[f.query == 1]).all()  # the same frames
