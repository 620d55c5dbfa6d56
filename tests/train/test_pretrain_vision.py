"""Vision pre-training (stage 0): located-object frames from annotations, a tower that learns to point at
the named object, and an export that `train.main` starts from."""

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
from train.pretrain_vision import grounding_frames, patch_index, pretrain_vision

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
    f = grounding_frames(dataset, S, frames=3)
    assert f.labels == ("blue bowl", "red cube")  # "move the red cube", "move the blue bowl"
    assert f.images.shape == (4 * 2 * 3, S, S, 3) and f.images.dtype == np.uint8
    scale = S / synthetic.SIZE
    for k, label in enumerate(("red cube", "blue bowl")):
        x1, y1, x2, y2 = synthetic.gt_sketch(k).boxes[0]
        rows = f.query == f.labels.index(label)
        np.testing.assert_allclose(f.centre[rows], [[(x1 + x2) / 2 * scale, (y1 + y2) / 2 * scale]] * 12)
    train_i, test_i = f.split(held_out=1)
    assert set(f.episode[test_i]) == {3} and set(f.episode[train_i]) == {0, 1, 2}


def test_tower_learns_to_point_and_keeps_the_model_tree(dataset, model):
    f = grounding_frames(dataset, model.config.vision.image_size, frames=3)
    init = jax.device_get(model.init(jax.random.key(0))["img"])
    tower, rows = pretrain_vision(
        model, f, init, steps=150, batch_size=8, lr=3e-3, held_out=1, log=lambda _: 0
    )
    assert jax.tree.structure(tower) == jax.tree.structure(init)
    for a, b in zip(jax.tree.leaves(tower), jax.tree.leaves(init), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(tower), jax.tree.leaves(init)))
    train_i, _ = f.split(held_out=1)
    mean_guess = np.abs(f.centre[train_i] - f.centre[train_i].mean(0)).mean()
    assert rows[-1]["train_px"] < 0.5 * mean_guess, (rows, mean_guess)
    assert [r["step"] for r in rows] == list(range(15, 151, 15))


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
    assert mcfg == model.config and meta["extra"]["pretrain_vision"]["labels"] == ["blue bowl", "red cube"]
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
