"""SigLIP vision encoder: shapes, scan/unrolled and remat equivalence, logical names, dtypes, sizes."""

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sketcher_jax import sharding
from sketcher_jax.models import siglip

B, N, OUT = 2, 3, 32
CFG = siglip.TINY


def _images(b=B, n=N, cfg=CFG, seed=0):
    shape = (b, n, cfg.image_size, cfg.image_size, 3)
    return jax.random.uniform(jax.random.key(seed), shape, minval=-1.0, maxval=1.0)


def _unstack(params, depth):
    """Scanned params (encoder/blocks stacked on axis 0) -> unrolled (encoder/blocks_i)."""
    params = jax.tree_util.tree_map(lambda x: x, params)  # shallow copy of the dicts
    enc = dict(params["params"]["encoder"])
    stacked = enc.pop("blocks")
    for i in range(depth):
        enc[f"blocks_{i}"] = jax.tree_util.tree_map(lambda x, i=i: x[i], stacked)
    return {"params": {**params["params"], "encoder": enc}}


def _count(tree) -> int:
    return sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(nn.unbox(tree)))


@pytest.fixture(scope="module")
def setup():
    model = siglip.VisionEncoder(CFG, out_width=OUT)
    images = _images()
    # rbg keys: the init compiles ~3x faster on CPU than with threefry (many small initialisers)
    boxed = jax.jit(model.init)(jax.random.key(1, impl="rbg"), images)
    params = nn.unbox(boxed)
    out = jax.jit(model.apply)(params, images)
    return model, images, boxed, params, out


def test_output_shape_and_finite(setup):
    _, _, _, _, out = setup
    assert out.shape == (B, N * CFG.num_patches, OUT)
    assert out.dtype == jnp.float32
    assert np.isfinite(np.asarray(out)).all()


def test_images_encoded_independently(setup):
    """Each view's tokens depend only on that view (views folded into the batch, no cross-image mixing)."""
    model, images, _, params, out = setup
    changed = images.at[:, 1].set(0.0)
    out2 = jax.jit(model.apply)(params, changed)
    p = CFG.num_patches
    np.testing.assert_allclose(out2[:, :p], out[:, :p], atol=1e-6)
    np.testing.assert_allclose(out2[:, 2 * p :], out[:, 2 * p :], atol=1e-6)
    assert not np.allclose(out2[:, p : 2 * p], out[:, p : 2 * p])


def test_scan_equals_unrolled(setup):
    model, images, _, params, out = setup
    unrolled = siglip.VisionEncoder(CFG, out_width=OUT, scan=False)
    ref_shapes = jax.tree_util.tree_map(
        lambda x: x.shape, nn.unbox(jax.eval_shape(unrolled.init, jax.random.key(0), images))
    )
    converted = _unstack(params, CFG.depth)
    assert jax.tree_util.tree_map(lambda x: x.shape, converted) == ref_shapes
    out_unrolled = jax.jit(unrolled.apply)(converted, images)
    np.testing.assert_allclose(out_unrolled, out, atol=1e-5, rtol=1e-5)


def _loss(model, params, images):
    return jnp.mean(model.apply(params, images) ** 2)


@pytest.fixture(scope="module")
def ref_grads(setup):
    model, images, _, params, _ = setup
    return jax.jit(jax.value_and_grad(lambda p: _loss(model, p, images)))(params)


@pytest.mark.parametrize("policy,scan", [("full", True), ("dots", True), ("nothing_saveable", False)])
def test_remat_does_not_change_outputs_or_grads(setup, ref_grads, policy, scan):
    _, images, _, params, _ = setup
    ref_loss, ref_grads = ref_grads
    rm = siglip.VisionEncoder(CFG, out_width=OUT, remat_policy=policy, scan=scan)
    p = params if scan else _unstack(params, CFG.depth)
    val, grads = jax.jit(jax.value_and_grad(lambda p: _loss(rm, p, images)))(p)
    np.testing.assert_allclose(val, ref_loss, rtol=1e-5)
    if not scan:
        ref_grads = _unstack(ref_grads, CFG.depth)
    jax.tree_util.tree_map(
        lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6, rtol=1e-4), grads, ref_grads
    )


def test_unknown_remat_policy_and_bad_shape_raise(setup):
    _, images, _, params, _ = setup
    with pytest.raises(ValueError, match="remat_policy"):
        jax.eval_shape(
            siglip.VisionEncoder(CFG, out_width=OUT, remat_policy="most").init, jax.random.key(0), images
        )
    with pytest.raises(ValueError, match=r"images must be \[B, N, 64, 64, 3\]"):
        siglip.VisionEncoder(CFG, out_width=OUT).apply(params, images[:, :, :32])
    with pytest.raises(ValueError, match="multiple of patch_size"):
        dataclasses.replace(CFG, image_size=70)


@pytest.mark.parametrize("scan", [True, False])
def test_every_param_has_logical_names(setup, scan):
    _, images, boxed, _, _ = setup
    if not scan:
        boxed = jax.eval_shape(
            siglip.VisionEncoder(CFG, out_width=OUT, scan=False).init, jax.random.key(0), images
        )
    vocabulary = {name for name, _ in sharding.DEFAULT_RULES}
    leaves = jax.tree_util.tree_leaves_with_path(boxed, is_leaf=lambda x: isinstance(x, nn.Partitioned))
    assert len(leaves) > 10
    for path, leaf in leaves:
        where = jax.tree_util.keystr(path)
        assert isinstance(leaf, nn.LogicallyPartitioned), where
        assert len(leaf.names) == leaf.value.ndim, where
        assert set(leaf.names) - {None} <= vocabulary, where
        assert any(n is not None for n in leaf.names), where
        if scan and "blocks" in where:
            assert leaf.names[0] == "layers" and leaf.value.shape[0] == CFG.depth, where


def test_bf16_compute(setup):
    _, images, _, params, out = setup
    model = siglip.VisionEncoder(CFG, out_width=OUT, dtype=jnp.bfloat16)
    out16 = jax.jit(model.apply)(params, images)
    assert out16.dtype == jnp.bfloat16 and out16.shape == out.shape
    err = np.abs(np.asarray(out16, np.float32) - np.asarray(out))
    assert err.max() < 0.1 * np.abs(np.asarray(out)).max()
    # bf16 storage of the params too
    model = siglip.VisionEncoder(CFG, out_width=OUT, dtype=jnp.bfloat16, param_dtype=jnp.bfloat16)
    shapes = jax.eval_shape(model.init, jax.random.key(0), images)
    assert {x.dtype for x in jax.tree_util.tree_leaves(nn.unbox(shapes))} == {jnp.dtype(jnp.bfloat16)}


def _expected_count(cfg: siglip.VisionConfig, out_width: int) -> int:
    w, m = cfg.width, cfg.mlp_dim
    block = 4 * (w * w + w) + (w * m + m) + (m * w + w) + 2 * 2 * w
    stem = cfg.patch_size**2 * 3 * w + w + cfg.num_patches * w
    return cfg.depth * block + stem + 2 * w + w * out_width + out_width


def test_so400m_param_count():
    """So400m/14 tower: 412.4M; with the projection to Gemma 2B's 2048 width: 414.8M."""
    cfg = siglip.SO400M_14
    assert cfg.num_patches == 256
    model = siglip.VisionEncoder(cfg, out_width=2048)
    shapes = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 1, 224, 224, 3)))
    n = _count(shapes)
    assert n == _expected_count(cfg, 2048) == 414_803_696
    tower = n - _count(shapes["params"]["head"])
    assert 405e6 < tower < 430e6


def test_vit_s16_param_count_and_low_resolution():
    cfg = dataclasses.replace(siglip.VIT_S_16, image_size=128)
    assert cfg.num_patches == 64
    model = siglip.VisionEncoder(cfg, out_width=512)
    shapes = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 2, 128, 128, 3)))
    assert _count(shapes) == _expected_count(cfg, 512)
    assert 21e6 < _count(shapes) < 23e6
