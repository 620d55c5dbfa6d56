"""Our params-only export format (sketcher_jax.checkpoints): exact round trip, atomic save, clear errors."""

import json
import os

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from sketcher_jax import checkpoints
from sketcher_jax.checkpoints import ExportError, load_export, save_export
from sketcher_jax.models import get_model_config
from tests.weights._tiny import assert_trees_equal, random_ours

TINY = get_model_config("tiny")


@pytest.fixture(scope="module")
def params():
    return random_ours(checkpoints.expected_params(TINY), seed=1)


@pytest.fixture(scope="module")
def export(tmp_path_factory, params):
    path = tmp_path_factory.mktemp("export") / "tiny"
    save_export(path, params, TINY, extra={"source": "test", "initialised": ["state_proj/kernel"]})
    return path


def test_round_trip_exact(export, params):
    assert sorted(os.listdir(export)) == ["metadata.json", "model_config.json", "params"]
    got, config, metadata = load_export(export)
    assert config == TINY
    assert metadata["extra"] == {"source": "test", "initialised": ["state_proj/kernel"]}
    assert metadata["num_leaves"] == 50
    assert_trees_equal(jax.device_get(got), params)
    assert isinstance(jax.tree.leaves(got)[0], jax.Array)


def test_bfloat16_round_trip(tmp_path):
    config = TINY.replace(param_dtype="bfloat16")
    p = random_ours(checkpoints.expected_params(config), seed=2)
    save_export(tmp_path / "e", p, config)
    got, got_config, _ = load_export(tmp_path / "e")
    assert got_config == config
    assert_trees_equal(jax.device_get(got), p)


def test_shardings(export):
    dev = jax.devices()[-1]
    got, _, _ = load_export(export, shardings=jax.sharding.SingleDeviceSharding(dev))
    assert all(leaf.devices() == {dev} for leaf in jax.tree.leaves(got))


def test_refuses_to_overwrite_and_overwrites(tmp_path, params):
    save_export(tmp_path / "e", params, TINY, extra={"n": 1})
    with pytest.raises(ExportError, match="already exists"):
        save_export(tmp_path / "e", params, TINY)
    save_export(tmp_path / "e", params, TINY, extra={"n": 2}, overwrite=True)
    assert load_export(tmp_path / "e")[2]["extra"] == {"n": 2}
    assert os.listdir(tmp_path) == ["e"]


def test_interrupted_save_leaves_nothing(tmp_path, params, monkeypatch):
    def boom(self, *a, **k):
        raise KeyboardInterrupt("simulated interruption")

    monkeypatch.setattr(ocp.StandardCheckpointer, "save", boom)
    with pytest.raises(KeyboardInterrupt):
        save_export(tmp_path / "e", params, TINY)
    assert os.listdir(tmp_path) == []


def test_save_validates_params(tmp_path, params):
    bad = {**params, "state_proj": {"kernel": np.zeros((9, 32), np.float32)}}
    with pytest.raises(ExportError) as e:
        save_export(tmp_path / "e", bad, TINY)
    msg = str(e.value)
    assert "missing leaves (1)" in msg and "state_proj/bias" in msg
    assert "state_proj/kernel: got (9, 32), expected (16, 32)" in msg
    assert not (tmp_path / "e").exists()


def test_missing_and_not_an_export(tmp_path):
    with pytest.raises(ExportError, match="does not exist"):
        load_export(tmp_path / "nope")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ExportError, match="not a directory"):
        load_export(tmp_path / "file")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ExportError, match="missing params, model_config.json, metadata.json"):
        load_export(tmp_path / "empty")


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("name", ["model_config.json", "metadata.json"])
def test_corrupt_json(tmp_path, export, name):
    e = _copy(export, tmp_path / "e")
    (e / name).write_text("{not json")
    with pytest.raises(ExportError, match=f"corrupt .*{name}"):
        load_export(e)


def test_config_does_not_match_params(tmp_path, export):
    e = _copy(export, tmp_path / "e")
    cfg = json.loads((e / "model_config.json").read_text())
    cfg["action_dim"] = 6
    (e / "model_config.json").write_text(json.dumps(cfg))
    with pytest.raises(ExportError) as err:
        load_export(e)
    msg = str(err.value)
    assert "shape mismatches (4)" in msg
    assert "action_in_proj/kernel: got (16, 32), expected (6, 32)" in msg
    assert "action_out_proj/bias: got (16,), expected (6,)" in msg


def test_unknown_config_field(tmp_path, export):
    e = _copy(export, tmp_path / "e")
    cfg = json.loads((e / "model_config.json").read_text())
    cfg["expert"]["widht"] = 3
    (e / "model_config.json").write_text(json.dumps(cfg))
    with pytest.raises(ExportError, match=r"unknown GemmaConfig fields at 'expert': \['widht'\]"):
        load_export(e)


def test_corrupt_params(tmp_path, export):
    e = _copy(export, tmp_path / "e")
    for root, _, files in os.walk(e / "params"):
        for f in files:
            if root != str(e / "params") or f == "manifest.ocdbt":
                os.remove(os.path.join(root, f))
    with pytest.raises(ExportError, match="corrupt params checkpoint"):
        load_export(e)
