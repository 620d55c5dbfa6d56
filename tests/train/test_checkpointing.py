"""`Checkpointer.restore_latest`: only a checkpoint shown to be unreadable is moved aside (and the
previous one restored); a checkpoint whose tree does not fit the run's train state, and any other
error, stop the run with every checkpoint left in place."""

import logging
import os
import shutil

import grain
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from train.checkpointing import Checkpointer, CheckpointMismatchError
from train.step import TrainState

PARAMS = {"llm": {"w": jnp.arange(12.0).reshape(3, 4), "b": jnp.zeros(4)}, "head": jnp.ones((4, 2))}


def _state(ema: bool, params=PARAMS, step: int = 0) -> TrainState:
    """A TrainState the way train.main builds one: Adam state, EMA params only when the EMA is on."""
    tx = optax.adam(1e-3)
    return TrainState(
        step=jnp.asarray(step, jnp.int32),
        params=params,
        opt_state=tx.init(params),
        ema_params=jax.tree.map(jnp.copy, params) if ema else None,
    )


def _abstract(state):
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), state)


def _data():
    return iter(grain.MapDataset.range(8).to_iter_dataset())


def _steps(workdir):
    return sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())


@pytest.fixture
def saved(tmp_path):
    """A workdir with checkpoints at steps 1 and 2 of an EMA-less run (the data iterator advanced
    once per step)."""
    ckpt = Checkpointer(tmp_path, every=1, keep=5, async_save=False)
    data = _data()
    for step in (1, 2):
        next(data)
        ckpt.save(step, _state(False, step=step), data, force=True)
    ckpt.wait()
    ckpt.close()
    return tmp_path


def _restore(workdir, target):
    ckpt = Checkpointer(workdir, every=1, keep=5, async_save=False)
    try:
        data = _data()
        restored = ckpt.restore_latest(_abstract(target), data)
        return restored, data
    finally:
        ckpt.close()


def test_restores_the_latest(saved):
    (state, step), data = _restore(saved, _state(False))
    assert step == 2 and int(state.step) == 2
    assert next(data) == 2  # the iterator resumes after the two elements consumed before the save
    np.testing.assert_array_equal(state.params["llm"]["w"], PARAMS["llm"]["w"])


@pytest.mark.parametrize("saved_ema", [False, True], ids=["ema-turned-on", "ema-turned-off"])
def test_ema_change_raises_and_moves_nothing(tmp_path, saved_ema):
    ckpt = Checkpointer(tmp_path, every=1, keep=5, async_save=False)
    for step in (1, 2):
        ckpt.save(step, _state(saved_ema, step=step), _data(), force=True)
    ckpt.wait()
    ckpt.close()
    with pytest.raises(CheckpointMismatchError) as info:
        _restore(tmp_path, _state(not saved_ema))
    message = str(info.value)
    assert str(tmp_path / "checkpoints" / "2") in message
    side = "in the checkpoint" if saved_ema else "in this run's state"
    assert f"ema_params.llm.w: {side} (float32[3, 4])" in message
    assert len(info.value.differences) == 3  # the three EMA leaves, nothing else
    assert all(d.startswith("ema_params.") for d in info.value.differences)
    assert _steps(tmp_path) == [1, 2]
    assert not (tmp_path / "checkpoints_unreadable").exists()


def test_shape_change_names_the_leaf(saved):
    params = {**PARAMS, "head": jnp.ones((4, 3))}  # e.g. another action dim / model size
    with pytest.raises(
        CheckpointMismatchError, match=r"params\.head: checkpoint float32\[4, 2\], this run float32\[4, 3\]"
    ):
        _restore(saved, _state(False, params=params))
    assert _steps(saved) == [1, 2] and not (saved / "checkpoints_unreadable").exists()


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _truncate_arrays(step_dir):
    for f in (step_dir / "state" / "d").iterdir():
        _truncate(f)


@pytest.mark.parametrize(
    "corrupt",
    [
        lambda d: _truncate(d / "state" / "_METADATA"),
        _truncate_arrays,
        lambda d: _truncate(d / "state" / "manifest.ocdbt"),
        lambda d: os.remove(d / "data" / "process_0-of-1.json"),
        lambda d: shutil.rmtree(d / "state"),
    ],
    ids=["truncated-metadata", "truncated-arrays", "truncated-manifest", "no-data-state", "no-state"],
)
# tensorstore's reads of a corrupt array finish on Orbax's event loop after it closed ("Event loop is
# closed"): noise from the failed read, not from the restore that follows
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_corrupt_latest_is_quarantined_and_the_previous_restored(saved, corrupt, caplog):
    corrupt(saved / "checkpoints" / "2")
    with caplog.at_level(logging.WARNING, logger="train.checkpointing"):
        (state, step), data = _restore(saved, _state(False))
    assert step == 1 and int(state.step) == 1
    assert next(data) == 1
    assert "checkpoint at step 2 is unreadable" in caplog.text
    assert _steps(saved) == [1]
    assert [p.name.split("-")[0] for p in (saved / "checkpoints_unreadable").iterdir()] == ["2"]


@pytest.mark.parametrize(
    "error", [MemoryError("out of memory"), OSError(5, "Input/output error"), RuntimeError("boom")]
)
def test_other_errors_propagate_and_move_nothing(saved, monkeypatch, error):
    def fail(*args, **kwargs):
        raise error

    monkeypatch.setattr("orbax.checkpoint.CheckpointManager.restore", fail)
    with pytest.raises(type(error)) as info:
        _restore(saved, _state(False))
    assert info.value is error
    assert _steps(saved) == [1, 2] and not (saved / "checkpoints_unreadable").exists()
