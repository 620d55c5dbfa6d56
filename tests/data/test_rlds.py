"""RLDS / TFDS: our TFDS-format writer, the Open-X (LIBERO layout) reader and its key mapping, conversion.

Datasets are written by the tests themselves (no downloads); only the `tf`-marked tests need TensorFlow
(`pytest -m tf`; they skip without it, or fail when SKETCHER_REQUIRE_TF=1)."""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest
import tensorflow_datasets as tfds

from sketcher_jax.data import DatasetError, EpisodeReader, rlds
from sketcher_jax.data.rlds import SKETCHER, RLDSMapping, RLDSMappingError, RLDSReader
from tests.data import _synthetic as S
from tests.data import _tfds_fixture

T_LIBERO, HW = 6, (12, 10)


def _png(img):
    return rlds._png(img)


def libero_features(wrist: bool = True):
    f = tfds.features
    obs = {
        "image": f.Image(shape=(*HW, 3), encoding_format="png"),
        "state": f.Tensor(shape=(8,), dtype=np.float32),
        "joint_state": f.Tensor(shape=(7,), dtype=np.float32),
    }
    if wrist:
        obs["wrist_image"] = f.Image(shape=(*HW, 3), encoding_format="png")
    return f.FeaturesDict(
        {
            "steps": f.Dataset(
                {
                    "observation": f.FeaturesDict(obs),
                    "action": f.Tensor(shape=(7,), dtype=np.float32),
                    "gripper": f.Scalar(dtype=np.float32),
                    "is_first": f.Scalar(dtype=np.bool_),
                    "is_last": f.Scalar(dtype=np.bool_),
                    "is_terminal": f.Scalar(dtype=np.bool_),
                    "reward": f.Scalar(dtype=np.float32),
                    "discount": f.Scalar(dtype=np.float32),
                    "language_instruction": f.Text(),
                }
            ),
            "episode_metadata": f.FeaturesDict({"file_path": f.Text()}),
        }
    )


def libero_episodes(n: int, wrist: bool = True, encoded: bool = True):
    """n raw Open-X-layout episodes (per-step lists) and their arrays for checking."""
    rng = np.random.default_rng(0)
    raws, truth = [], []
    for i in range(n):
        T = T_LIBERO + i
        base = rng.integers(0, 256, (T, *HW, 3), dtype=np.uint8)
        wr = rng.integers(0, 256, (T, *HW, 3), dtype=np.uint8)
        state = rng.normal(size=(T, 8)).astype(np.float32)
        joints = rng.normal(size=(T, 7)).astype(np.float32)
        action = rng.normal(size=(T, 7)).astype(np.float32)
        grip = rng.normal(size=(T,)).astype(np.float32)
        steps = []
        for t in range(T):
            obs = {
                "image": _png(base[t]) if encoded else base[t],
                "state": state[t],
                "joint_state": joints[t],
            }
            if wrist:
                obs["wrist_image"] = _png(wr[t]) if encoded else wr[t]
            steps.append(
                {
                    "observation": obs,
                    "action": action[t],
                    "gripper": grip[t],
                    "is_first": t == 0,
                    "is_last": t == T - 1,
                    "is_terminal": t == T - 1,
                    "reward": float(t == T - 1),
                    "discount": 1.0,
                    "language_instruction": f"put the bowl on plate {i}",
                }
            )
        raws.append({"steps": steps, "episode_metadata": {"file_path": f"ep{i}.hdf5"}})
        truth.append(dict(base=base, wrist=wr, state=state, joints=joints, action=action, grip=grip))
    return raws, truth


def write_libero(path, n: int = 3, wrist: bool = True):
    """An Open-X (LIBERO layout) dataset in TFDS array_record format, written without TensorFlow."""
    os.makedirs(path)
    identity = tfds.core.dataset_info.DatasetIdentity(
        name="libero_toy", version="1.0.0", data_dir=os.fspath(path), module_name=""
    )
    info = tfds.core.DatasetInfo(builder=identity, features=libero_features(wrist))
    writer = tfds.core.SequentialWriter(ds_info=info, max_examples_per_shard=2, file_format="array_record")
    writer.initialize_splits(["train"])
    raws, truth = libero_episodes(n, wrist)
    writer.add_examples({"train": raws})
    writer.close_all()
    return truth


@pytest.fixture(scope="module")
def libero_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("rlds") / "libero_toy" / "1.0.0"
    truth = write_libero(path)
    return path, truth


@pytest.fixture(scope="module")
def ours(tmp_path_factory):
    eps = [S.episode(i) for i in range(3)] + [S.episode(9, annotated=False)]
    path = tmp_path_factory.mktemp("ours") / "sketcher_rlds"
    assert rlds.write_rlds(path, eps, episodes_per_shard=2) == 4
    return path, eps


def _same(a, b):
    for k in ("base_rgb", "wrist_rgb", "state", "action", "is_first", "is_last"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
    assert a.language_instruction == b.language_instruction
    assert a.annotation == b.annotation


def test_writer_round_trip_and_tfds_layout(ours):
    path, eps = ours
    r = RLDSReader(path, mapping=SKETCHER)
    assert len(r) == 4 and r.random_access
    for i in (0, 3, 1):  # random access across shards
        _same(r[i], eps[i])
    assert r[3].annotation is None
    # a plain TFDS dataset: the RLDS layout the issue specifies, readable with builder_from_directory
    builder = tfds.builder_from_directory(os.fspath(path))
    paths = set(rlds.feature_paths(builder.info.features))
    assert {
        "steps/observation/base_rgb",
        "steps/observation/wrist_rgb",
        "steps/observation/state",
        "steps/action",
        "steps/is_first",
        "steps/is_last",
        "steps/is_terminal",
        "steps/language_instruction",
        "language_instruction",
        "annotation",
    } == paths
    raw = builder.as_data_source(split="train")[0]
    assert json.loads(raw["annotation"])["subtasks"][0]["start"] == 0
    assert len(raw["steps"]) == S.T


def test_writer_is_atomic_and_refuses_to_overwrite(ours, tmp_path):
    path, eps = ours
    with pytest.raises(FileExistsError):
        rlds.write_rlds(path, eps)

    def broken():
        yield eps[0]
        raise RuntimeError("interrupted")

    out = tmp_path / "half"
    with pytest.raises(RuntimeError, match="interrupted"):
        rlds.write_rlds(out, broken())
    assert os.listdir(tmp_path) == []  # nothing left behind, no temporary directory either
    other = eps[0].replace(state=np.zeros((S.T, 2), np.float32), annotation=None)
    with pytest.raises(DatasetError, match="differ"):
        rlds.write_rlds(out, [eps[0], other])


def test_libero_layout(libero_dir):
    path, truth = libero_dir
    r = RLDSReader(path)  # LIBERO is the default mapping
    assert len(r) == 3
    for i in (2, 0):
        ep, t = r[i], truth[i]
        np.testing.assert_array_equal(ep.base_rgb, t["base"])
        np.testing.assert_array_equal(ep.wrist_rgb, t["wrist"])
        np.testing.assert_array_equal(ep.state, t["state"])
        np.testing.assert_array_equal(ep.action, t["action"])
        assert ep.language_instruction == f"put the bowl on plate {i}"
        assert ep.is_first[0] and ep.is_last[-1] and ep.is_last.sum() == 1
        assert ep.annotation is None
    assert [e.num_steps for e in r] == [T_LIBERO, T_LIBERO + 1, T_LIBERO + 2]


def test_custom_mapping_concatenates_and_rotates(libero_dir, tmp_path):
    path, truth = libero_dir
    m = RLDSMapping(
        state=("steps/observation/joint_state", "steps/gripper"),
        action=("steps/action", "steps/gripper"),
        wrist_rgb=None,
        is_first=None,
        is_last=None,
        rotate_images=True,
    )
    file = tmp_path / "mapping.json"
    file.write_text(json.dumps(m.to_dict()))
    m2 = rlds.get_mapping(os.fspath(file))
    assert m2 == m
    ep = RLDSReader(path, mapping=m2)[1]
    t = truth[1]
    np.testing.assert_array_equal(ep.state, np.concatenate([t["joints"], t["grip"][:, None]], 1))
    np.testing.assert_array_equal(ep.action[:, -1], t["grip"])
    np.testing.assert_array_equal(ep.base_rgb, t["base"][:, ::-1, ::-1])
    assert not ep.wrist_rgb.any() and ep.wrist_rgb.shape == ep.base_rgb.shape


def test_mapping_errors_name_the_problem(libero_dir, tmp_path):
    path, _ = libero_dir
    with pytest.raises(
        RLDSMappingError, match=r"'wrist_rgb'.*'steps/observation/wrist_rgb'.*steps/observation/image"
    ):
        RLDSReader(path, mapping=RLDSMapping(wrist_rgb="steps/observation/wrist_rgb"))
    with pytest.raises(RLDSMappingError, match=r"state\[1\].*'steps/observation/ee'"):
        RLDSReader(path, mapping=RLDSMapping(state=("steps/observation/state", "steps/observation/ee")))
    with pytest.raises(RLDSMappingError, match="RGB image"):
        RLDSReader(path, mapping=RLDSMapping(base_rgb="steps/observation/state"))
    with pytest.raises(RLDSMappingError, match="per-step"):
        RLDSReader(path, mapping=RLDSMapping(base_rgb="episode_metadata/file_path"))
    with pytest.raises(ValueError, match="unknown RLDSMapping keys.*'images'"):
        RLDSMapping.from_dict({"images": "x"})
    with pytest.raises(ValueError, match="unknown RLDS mapping"):
        rlds.get_mapping("openx-nonexistent")
    with pytest.raises(DatasetError, match="no dataset_info.json"):
        RLDSReader(tmp_path)
    with pytest.raises(DatasetError, match="no split 'test'"):
        RLDSReader(path, split="test")


def test_convert_to_episode_dataset(libero_dir, ours, tmp_path):
    path, truth = libero_dir
    info = rlds.main(
        ["convert", "--src", os.fspath(path), "--out", os.fspath(tmp_path / "conv"), "--image-size", "8"]
    )
    assert info == 0
    r = EpisodeReader(tmp_path / "conv")
    assert len(r) == 3 and r.features["base_rgb"]["shape"] == [8, 8, 3]
    np.testing.assert_array_equal(r[0].action, truth[0]["action"])
    assert r.norm_stats().action.dim == 7
    # our own layout converts back to what was written, annotation included
    src, eps = ours
    rlds.convert(src, tmp_path / "back", mapping="sketcher", max_episodes=2)
    back = EpisodeReader(tmp_path / "back")
    assert len(back) == 2
    _same(back[1], eps[1])
    assert back.info["episodes"][0]["reasoning_steps"] == eps[0].annotation.reasoning_steps()


# -- the CLI ------------------------------------------------------------------------------------------


def test_show_prints_features_and_episode_0(libero_dir, capsys):
    path, _ = libero_dir
    assert rlds.main(["show", "--src", os.fspath(path)]) == 0
    out = capsys.readouterr().out
    assert "steps/observation/image" in out and "Image (12, 10, 3) uint8" in out
    assert "split 'train': 3 episodes, stored as array_record" in out
    assert f"episode 0: {T_LIBERO} steps" in out and "'put the bowl on plate 0'" in out


def _cli_error(argv, capsys) -> str:
    assert rlds.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert 1 <= len(err) <= 2 and err[0].startswith("sketcher_jax.data.rlds: error: "), err
    return "\n".join(err)


def test_cli_user_errors_exit_2_with_one_line(libero_dir, tmp_path, capsys):
    path = os.fspath(libero_dir[0])
    bad_json = tmp_path / "bad.json"
    bad_json.write_text('{"state": 5}')
    cases = {
        "directory does not exist": ["show", "--src", os.fspath(tmp_path / "missing")],
        "no dataset_info.json": ["show", "--src", os.fspath(tmp_path)],
        "unknown RLDS mapping 'openx'": ["show", "--src", path, "--mapping", "openx"],
        "'steps/observation/base_rgb' is not in": ["show", "--src", path, "--mapping", "sketcher"],
        "RLDSMapping.state: bad value 5": ["show", "--src", path, "--mapping", os.fspath(bad_json)],
        "no split 'test'": ["show", "--src", path, "--split", "test"],
    }
    for want, argv in cases.items():
        assert want in _cli_error(argv, capsys), argv
    out = os.fspath(tmp_path / "conv")
    not_tfds = ["convert", "--src", os.fspath(tmp_path), "--out", out]
    assert "no dataset_info.json" in _cli_error(not_tfds, capsys)
    os.makedirs(out)
    assert "already exists" in _cli_error(["convert", "--src", path, "--out", out], capsys)


def test_missing_tf_extra_skips_or_fails_under_require(monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorflow", None)  # import tensorflow -> ImportError
    monkeypatch.delenv(_tfds_fixture.REQUIRE_ENV, raising=False)
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="tensorflow"):
        _tfds_fixture.require_tf()
    monkeypatch.setenv(_tfds_fixture.REQUIRE_ENV, "1")
    with pytest.raises(pytest.fail.Exception, match="forbids skipping"):
        _tfds_fixture.require_tf()
    monkeypatch.delenv(_tfds_fixture.REQUIRE_ENV)
    monkeypatch.setenv("CI", "1")  # as .ci/run sets it
    with pytest.raises(pytest.fail.Exception, match="forbids skipping"):
        _tfds_fixture.require_tf()


# -- with TensorFlow: datasets written by TFDS's own TF-based builder (`pytest -m tf`) ------------------


def _store_with_tf(data_dir, file_format):
    """2 LIBERO-layout episodes written by `tfds.dataset_builders.store_as_tfds_dataset` (TensorFlow)."""
    raws, truth = libero_episodes(2, encoded=False)
    builder = tfds.dataset_builders.store_as_tfds_dataset(
        name="libero_tf",
        version="1.0.0",
        features=libero_features(),
        split_datasets={"train": list(enumerate(raws))},
        data_dir=os.fspath(data_dir),
        file_format=file_format,
        disable_shuffling=True,
    )
    return builder.data_dir, truth


@pytest.fixture(scope="module")
def tfrecord_dir(tmp_path_factory):
    """A TFDS-written tfrecord dataset in the LIBERO layout (how most Open-X releases ship)."""
    return _store_with_tf(tmp_path_factory.mktemp("tfrecord"), "tfrecord")


@pytest.mark.tf
def test_reads_tf_written_array_record(tmp_path):
    path, truth = _store_with_tf(tmp_path, "array_record")
    r = RLDSReader(path)
    np.testing.assert_array_equal(r[1].base_rgb, truth[1]["base"])
    np.testing.assert_array_equal(r[0].action, truth[0]["action"])


@pytest.mark.tf
def test_reads_tfrecord_sequentially_with_tf(tfrecord_dir):
    path, truth = tfrecord_dir
    r = RLDSReader(path)
    assert not r.random_access
    with pytest.raises(DatasetError, match="no random access"):
        r[0]
    eps = list(r)
    assert len(eps) == 2
    np.testing.assert_array_equal(eps[1].wrist_rgb, truth[1]["wrist"])
    np.testing.assert_array_equal(eps[0].state, truth[0]["state"])


@pytest.mark.tf
def test_show_on_tfrecord(tfrecord_dir, capsys, monkeypatch):
    path, _ = tfrecord_dir
    assert rlds.main(["show", "--src", os.fspath(path)]) == 0
    out = capsys.readouterr().out
    assert "steps/observation/wrist_image" in out and "split 'train': 2 episodes, stored as tfrecord" in out
    assert f"episode 0: {T_LIBERO} steps" in out and "'put the bowl on plate 0'" in out
    monkeypatch.setitem(sys.modules, "tensorflow", None)  # as without the tf extra
    assert "needs TensorFlow" in _cli_error(["show", "--src", os.fspath(path)], capsys)


@pytest.mark.tf
def test_convert_tfrecord(tfrecord_dir, tmp_path, capsys):
    path, truth = tfrecord_dir
    out = tmp_path / "conv"
    assert rlds.main(["convert", "--src", os.fspath(path), "--out", os.fspath(out)]) == 0
    assert f"wrote 2 episodes ({2 * T_LIBERO + 1} steps)" in capsys.readouterr().out
    r = EpisodeReader(out)
    assert len(r) == 2 and r.features["base_rgb"]["shape"] == [*HW, 3]
    for i in range(2):
        ep = r[i]
        np.testing.assert_array_equal(ep.base_rgb, truth[i]["base"])
        np.testing.assert_array_equal(ep.wrist_rgb, truth[i]["wrist"])
        np.testing.assert_array_equal(ep.action, truth[i]["action"])
        assert ep.language_instruction == f"put the bowl on plate {i}"
    assert r.norm_stats().state.dim == 8
