"""openpi / PaliGemma import and openpi export on the `tiny` variant (CPU, small shapes)."""

import json

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from sketcher_jax import checkpoints
from sketcher_jax.models import SketcherModel, get_model_config
from sketcher_jax.weights import mapping, openpi, paligemma
from sketcher_jax.weights.__main__ import main
from sketcher_jax.weights.mapping import WeightsError
from tests.weights._tiny import (
    OPENPI_TINY,
    assert_trees_equal,
    flat,
    random_openpi_tiny,
    random_ours,
    tiny_forward,
    write_openpi_checkpoint,
)

TINY = get_model_config("tiny")


def cli(cmd, src_flag, src, out, *extra):
    return main([cmd, src_flag, str(src), "--out", str(out), *extra])


@pytest.fixture(scope="module")
def source():
    return random_openpi_tiny(seed=0)


@pytest.fixture(scope="module")
def imported(tmp_path_factory, source):
    """The hand-built random openpi tree, written with Orbax as openpi does, imported by the CLI."""
    root = tmp_path_factory.mktemp("openpi")
    params_dir = write_openpi_checkpoint(root / "ckpt", source)
    assert cli("import-openpi", "--params", params_dir, root / "export", "--variant", "tiny") == 0
    return checkpoints.load_export(root / "export")


def test_layout_matches_handwritten_list():
    layout = mapping.openpi_layout(TINY)
    assert sorted(layout) == sorted(OPENPI_TINY)
    for k, (shape, _) in OPENPI_TINY.items():
        assert tuple(layout[k].shape) == shape, k


def test_pi0_layout_has_openpi_shapes():
    """pi0 sizes from openpi's source (So400m/14 at 224 px, Gemma 2B + 300M, action_dim 32); eval_shape."""
    layout = mapping.openpi_layout(get_model_config("pi0"))
    assert len(layout) == 50
    want = {
        "PaliGemma/img/embedding/kernel": (14, 14, 3, 1152),
        "PaliGemma/img/pos_embedding": (1, 256, 1152),
        "PaliGemma/img/Transformer/encoderblock/MultiHeadDotProductAttention_0/query/kernel": (
            27,
            1152,
            16,
            72,
        ),
        "PaliGemma/img/Transformer/encoderblock/MlpBlock_0/Dense_0/kernel": (27, 1152, 4304),
        "PaliGemma/img/head/kernel": (1152, 2048),
        "PaliGemma/llm/embedder/input_embedding": (257_152, 2048),
        "PaliGemma/llm/layers/attn/q_einsum/w": (18, 8, 2048, 256),
        "PaliGemma/llm/layers/attn/kv_einsum_1/w": (18, 2, 1, 1024, 256),
        "PaliGemma/llm/layers/mlp/gating_einsum": (18, 2, 2048, 16_384),
        "PaliGemma/llm/layers/mlp_1/linear": (18, 4096, 1024),
        "action_time_mlp_in/kernel": (2048, 1024),
        "action_out_proj/kernel": (1024, 32),
    }
    for k, shape in want.items():
        assert tuple(layout[k].shape) == shape, k


def test_import_openpi_checkpoint(imported, source):
    params, config, metadata = imported
    assert config == TINY
    got = flat(jax.device_get(params))
    assert len(got) == len(OPENPI_TINY)
    for k, (shape, ours) in OPENPI_TINY.items():
        np.testing.assert_array_equal(got[ours].reshape(shape), source[k], err_msg=k)
    report = metadata["extra"]["import"]
    assert len(report["mapped"]) == 50 and report["dropped"] == {} and report["initialised"] == {}
    assert report["mapped"]["img/pos_embedding"] == "PaliGemma/img/pos_embedding"
    assert metadata["extra"]["source"]["kind"] == "openpi"


def test_parent_dir_and_nnx_value_suffix(tmp_path, source):
    write_openpi_checkpoint(tmp_path / "ckpt", source, nnx_value=True)
    got = openpi.read_openpi_params(tmp_path / "ckpt")  # the parent of params/
    assert sorted(got) == sorted(source)
    params, report = openpi.import_openpi(tmp_path / "ckpt" / "params", TINY)
    assert len(report.mapped) == 50
    np.testing.assert_array_equal(
        params["llm"]["layers"]["attn"]["q_einsum_1"], source["PaliGemma/llm/layers/attn/q_einsum_1/w"]
    )


def test_round_trip_import_export_exact(tmp_path):
    p = random_ours(checkpoints.expected_params(TINY), seed=5)
    checkpoints.save_export(tmp_path / "ours", p, TINY)
    assert cli("export-openpi", "--params", tmp_path / "ours", tmp_path / "openpi") == 0
    raw = openpi.read_openpi_params(tmp_path / "openpi" / "params")
    assert sorted(raw) == sorted(OPENPI_TINY)
    assert cli("import-openpi", "--params", tmp_path / "openpi", tmp_path / "back", "--variant", "tiny") == 0
    back, config, _ = checkpoints.load_export(tmp_path / "back")
    assert config == TINY
    assert_trees_equal(jax.device_get(back), p)


def test_round_trip_bfloat16_and_unscanned():
    for config in (TINY.replace(param_dtype="bfloat16"), TINY.replace(scan=False)):
        p = random_ours(mapping.our_abstract(config), seed=6)
        tree = mapping.to_openpi(p, config)
        assert sorted(flat(tree)) == sorted(OPENPI_TINY)
        back, report = mapping.from_openpi(flat(tree), config)
        assert not report.initialised and not report.casts
        assert_trees_equal(back, p)


def test_source_dtype_is_cast_and_reported(source):
    bf = {k: v.astype(ml_dtypes.bfloat16) for k, v in source.items()}
    params, report = mapping.from_openpi(bf, TINY)
    assert set(report.casts.values()) == {"bfloat16->float32"} and len(report.casts) == 50
    assert params["img"]["head"]["kernel"].dtype == np.float32


def test_shape_mismatch_missing_and_unexpected_are_listed(source):
    bad = dict(source)
    bad["PaliGemma/llm/layers/mlp_1/linear"] = np.zeros((2, 65, 32), np.float32)
    del bad["state_proj/bias"]
    bad["PaliGemma/llm/layers/attn/qkv_einsum/w"] = np.zeros((3,), np.float32)
    with pytest.raises(WeightsError) as e:
        mapping.from_openpi(bad, TINY)
    msg = str(e.value)
    assert "shape mismatches (1)" in msg
    assert "PaliGemma/llm/layers/mlp_1/linear: got (2, 65, 32), expected (2, 64, 32)" in msg
    assert "missing leaves (1)" in msg and "state_proj/bias (from state_proj/bias)" in msg
    assert "unexpected leaves (no mapping) (1)" in msg and "PaliGemma/llm/layers/attn/qkv_einsum/w" in msg


def test_cli_error_exit_code(tmp_path, source, capsys):
    bad = dict(source)
    bad["PaliGemma/img/head/kernel"] = np.zeros((64, 65), np.float32)
    write_openpi_checkpoint(tmp_path / "ckpt", bad)
    assert cli("import-openpi", "--params", tmp_path / "ckpt", tmp_path / "e", "--variant", "tiny") == 2
    assert "PaliGemma/img/head/kernel: got (64, 65), expected (64, 64)" in capsys.readouterr().err
    assert not (tmp_path / "e").exists()


def test_pi05_leaves_are_refused_then_dropped_and_reported():
    layout = mapping.openpi_pi05_layout(TINY)
    assert layout["PaliGemma/llm/layers/pre_ffw_norm_1/Dense_0/kernel"].shape == (2, 32, 96)
    assert layout["PaliGemma/llm/final_norm_1/Dense_0/bias"].shape == (96,)
    assert layout["time_mlp_in/kernel"].shape == (32, 32)
    with pytest.raises(WeightsError) as e:
        mapping.from_openpi(layout, TINY, dry_run=True)
    msg = str(e.value)
    assert "--allow-partial" in msg and "time_mlp_out/kernel: pi0.5 time MLP" in msg
    assert "llm/final_norm_1/scale (from PaliGemma/llm/final_norm_1/scale)" in msg
    _, report = mapping.from_openpi(layout, TINY, allow_partial=True, dry_run=True)
    assert len(report.dropped) == 10 and len(report.initialised) == 9 and len(report.mapped) == 41
    assert "PaliGemma/llm/layers/pre_attention_norm_1/Dense_0/kernel" in report.dropped
    assert {"state_proj/kernel", "llm/layers/pre_ffw_norm_1/scale"} <= set(report.initialised)


def test_lora_leaves_are_refused(source):
    lora = {**source, "PaliGemma/llm/layers/attn/q_einsum/lora_a": np.zeros((2, 2, 64, 4), np.float32)}
    with pytest.raises(WeightsError, match="q_einsum/lora_a: LoRA adapter"):
        mapping.from_openpi(lora, TINY)


def test_paligemma_npz(tmp_path, source):
    keep = [k for k in OPENPI_TINY if mapping.component(OPENPI_TINY[k][1]) in ("vision", "backbone")]
    assert len(keep) == 32
    npz = {"params/" + k[len("PaliGemma/") :]: source[k] for k in keep}
    npz["params/llm/final_norm/scale"] = npz["params/llm/final_norm/scale"].astype(ml_dtypes.bfloat16)
    np.savez(tmp_path / "pt_224.npz", **npz)  # bf16 is stored as raw 2-byte values, as big_vision's .bf16.npz
    npz_path = tmp_path / "pt_224.npz"
    assert cli("import-paligemma", "--npz", npz_path, tmp_path / "e", "--variant", "tiny", "--seed", "3") == 0
    params, _, metadata = checkpoints.load_export(tmp_path / "e")
    got = flat(jax.device_get(params))
    for k in keep:
        want = npz["params/" + k[len("PaliGemma/") :]].astype(np.float32)
        np.testing.assert_array_equal(got[OPENPI_TINY[k][1]].reshape(OPENPI_TINY[k][0]), want, err_msg=k)
    report = metadata["extra"]["import"]
    assert report["counts"]["expert"] == {"mapped": 0, "initialised": 8}
    assert report["counts"]["action head"] == {"mapped": 0, "initialised": 10}
    assert report["casts"] == {"llm/final_norm/scale": "bfloat16->float32"}
    assert metadata["extra"]["seed"] == 3
    # freshly initialised with the model's own initialisers (seeded): kernels random, norm scales zero
    assert np.std(got["llm/layers/attn/q_einsum_1"]) > 0 and np.std(got["action_out_proj/kernel"]) > 0
    assert not np.any(got["llm/final_norm_1/scale"])
    with pytest.raises(WeightsError, match="keys outside params/img and params/llm"):
        np.savez(tmp_path / "bad.npz", **{"params/txt/x": np.zeros(2)})
        paligemma.read_paligemma_npz(tmp_path / "bad.npz")


def test_imported_forward_matches(imported, source):
    """The imported tiny model runs, and its forward equals one using the same weights placed by hand (and
    the unscanned layout of the same weights)."""
    params, config, _ = imported
    by_hand = {}
    for k, (_, ours) in OPENPI_TINY.items():
        node = by_hand
        *parents, last = ours.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = jnp.asarray(source[k].reshape(-1)).reshape(flat(params)[ours].shape)
    model = SketcherModel(config)
    b = model.dummy_batch(2, 6)
    rng = np.random.default_rng(0)
    obs = b.obs.replace(
        images=jnp.asarray(rng.uniform(-1, 1, b.obs.images.shape), jnp.float32),
        tokens=jnp.asarray(rng.integers(7, 1024, b.obs.tokens.shape), jnp.int32),
        state=jnp.asarray(rng.normal(size=b.obs.state.shape), jnp.float32),
    )
    x_t = jnp.asarray(rng.normal(size=b.actions.shape), jnp.float32)
    t = jnp.array([0.3, 0.9])
    fwd = tiny_forward(model)
    text, v = fwd(params, obs, x_t, t)
    text2, v2 = fwd(by_hand, obs, x_t, t)
    assert np.all(np.isfinite(v)) and float(jnp.std(v)) > 0
    np.testing.assert_array_equal(v, v2)
    np.testing.assert_array_equal(text, text2)
    unscanned, _ = mapping.from_openpi(source, config.replace(scan=False))
    assert "layers_1" in unscanned["llm"] and "blocks_1" in unscanned["img"]["encoder"]
    text3, v3 = tiny_forward(SketcherModel(config.replace(scan=False)))(unscanned, obs, x_t, t)
    np.testing.assert_allclose(v3, v, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(text3, text, rtol=1e-5, atol=1e-5)


def test_table_command(capsys):
    assert main(["table", "--variant", "tiny"]) == 0
    out = capsys.readouterr().out
    assert "50 table entries" in out and "total        mapped  32  initialised  18" in out


def test_metadata_is_json(imported):
    json.dumps(imported[2])
