"""JAX rasteriser vs OpenCV drawing, masking, jit/vmap/batching, dtypes and ranges.

Compilations are kept few: every per-primitive case is rendered by one jitted batched call.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sketcher_jax.sketch import ROTATION_KEYS, Rotation, Sketch, SketchSpec, empty, stack, to_arrays
from sketcher_jax.sketch.draw import draw
from sketcher_jax.sketch.render import DEFAULT_STYLE, Style, coverage, dash_intervals, render

H = W = 224


def _cases() -> dict[str, Sketch]:
    cases = {}
    for i, b in enumerate([(20, 30, 120, 90), (50.5, 60.3, 180.2, 200.7), (5, 5, 15, 12)]):
        cases[f"box{i}"] = Sketch(boxes=[b])
    for i, p in enumerate([(40, 50), (150.3, 100.7), (0, 0)]):
        cases[f"point{i}"] = Sketch(points=[p])
    for i, p in enumerate([(60, 60), (170.4, 150.6)]):
        cases[f"star_point{i}"] = Sketch(star_points=[p])
    for i, a in enumerate(
        [(20, 20, 200, 150), (100, 200, 100, 40), (30.5, 180.2, 90.7, 170.1), (50, 50, 56, 53)]
    ):
        cases[f"arrow{i}"] = Sketch(arrows=[a])
    for i, a in enumerate([(20, 200, 200, 30), (40, 40, 180, 40), (30.5, 100.2, 70.7, 190.1)]):
        cases[f"jagged_arrow{i}"] = Sketch(jagged_arrows=[a])
    for key in ROTATION_KEYS:
        _, axis, direction = key.split("_")
        for i, c in enumerate([(60, 60), (150.5, 140.3)]):
            cases[f"{key}_{i}"] = Sketch(rotations=[Rotation(axis, direction, c)])
    cases["everything"] = Sketch(
        boxes=[(10, 10, 100, 80)],
        points=[(120, 30), (150.5, 40.3)],
        star_points=[(190, 30)],
        arrows=[(120, 30, 200, 100)],
        jagged_arrows=[(20, 200, 100, 120)],
        rotations=[Rotation("x", "cw", (60, 160)), Rotation("z", "ccw", (180, 180))],
    )
    return cases


CASES = _cases()
_coverage = jax.jit(coverage, static_argnames=("height", "width", "style"))


@pytest.fixture(scope="module")
def case_coverage() -> dict[str, np.ndarray]:
    batch = stack([to_arrays(s) for s in CASES.values()])
    cov = np.asarray(_coverage(batch, height=H, width=W))
    return dict(zip(CASES, cov, strict=True))


def _black() -> np.ndarray:
    return np.zeros((H, W, 3), np.uint8)


@pytest.mark.parametrize("name", list(CASES))
def test_rasteriser_matches_opencv(case_coverage, name):
    cov = case_coverage[name]
    assert cov.shape == (H, W) and cov.dtype == np.float32
    assert 0.0 <= cov.min() and cov.max() <= 1.0
    drawn = draw(_black(), CASES[name])
    ours, theirs = cov > 0.5, drawn[..., 0] > 127
    assert theirs.any() and ours.any()
    iou = (ours & theirs).sum() / (ours | theirs).sum()
    assert iou >= 0.7, f"{name}: IoU {iou:.3f}"
    assert not drawn[..., 1:].any()  # pure red on black


def test_rotation_glyphs_differ_by_axis_and_direction(case_coverage):
    masks = [case_coverage[f"{k}_0"] > 0.5 for k in ROTATION_KEYS]
    for i in range(len(masks)):
        for j in range(i):
            assert (masks[i] != masks[j]).any(), (ROTATION_KEYS[i], ROTATION_KEYS[j])


def test_dashed_arrow_has_gaps(case_coverage):
    # The horizontal dashed arrow at y = 40 from x = 40: the shaft row alternates ink and gaps.
    row = case_coverage["jagged_arrow1"][40, 40:160] > 0.5
    changes = np.count_nonzero(np.diff(row.astype(int)))
    assert changes >= 2 * (len(dash_intervals(120.0, DEFAULT_STYLE)) - 3)
    solid = case_coverage["arrow1"]  # a solid arrow has no gaps along its shaft
    assert (solid[60:180, 100] > 0.5).all()


def test_empty_and_masked_slots_draw_nothing():
    a = empty(SketchSpec())
    assert float(jnp.max(_coverage(a, height=H, width=W))) == 0.0
    # Garbage (even NaN) in masked slots is ignored.
    junk = to_arrays(Sketch(points=[(50, 50)]))
    junk = junk.replace(
        boxes=np.full_like(junk.boxes, np.nan),
        points=junk.points.copy(),
        arrows=np.full_like(junk.arrows, 1e30),
        rotations=np.full_like(junk.rotations, np.nan),
    )
    junk.points[1:] = np.nan
    ref = _coverage(to_arrays(Sketch(points=[(50, 50)])), height=H, width=W)
    np.testing.assert_array_equal(np.asarray(_coverage(junk, height=H, width=W)), np.asarray(ref))

    img = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    np.testing.assert_array_equal(np.asarray(render(img, a)), img)
    f = img.astype(np.float32) / 255
    np.testing.assert_array_equal(np.asarray(render(f, a)), f)
    np.testing.assert_array_equal(draw(img, Sketch()), img)


def _batch(n=3):
    sketches = list(CASES.values())[-n:]
    rng = np.random.default_rng(1)
    return (
        sketches,
        stack([to_arrays(s) for s in sketches]),
        rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8),
    )


def test_jit_batched_vmap_and_eager_agree():
    sketches, arrays, images = _batch()
    jrender = jax.jit(render)
    batched = np.asarray(jrender(images, arrays))
    assert batched.shape == images.shape and batched.dtype == np.uint8
    single = [np.asarray(jrender(images[i], to_arrays(s))) for i, s in enumerate(sketches)]
    np.testing.assert_array_equal(batched, np.stack(single))
    vmapped = np.asarray(jax.jit(jax.vmap(render))(images, arrays))
    np.testing.assert_array_equal(vmapped, batched)
    eager = np.asarray(render(images[0], to_arrays(sketches[0])))
    assert np.abs(eager.astype(int) - single[0]).max() <= 1
    # The sketch was drawn: red went up where coverage is full.
    cov = np.asarray(_coverage(to_arrays(sketches[0]), height=H, width=W))
    full = cov == 1.0
    assert full.any() and (single[0][full] == (255, 0, 0)).all()


def test_float_images_color_alpha_and_range():
    sketches, arrays, images = _batch(2)
    as_float = images.astype(np.float32) / 255
    jrender = jax.jit(render)
    u8 = np.asarray(jrender(images, arrays))
    f32 = np.asarray(jrender(as_float, arrays))
    assert f32.dtype == np.float32 and f32.shape == images.shape
    assert 0.0 <= f32.min() and f32.max() <= 1.0
    assert np.abs(f32 * 255 - u8).max() <= 0.5 + 1e-3
    # Traced colour / alpha / thickness; white at half alpha stays in range and brightens.
    out = np.asarray(jrender(as_float, arrays, color=jnp.array([255.0, 255, 255]), alpha=0.5, thickness=3.0))
    assert 0.0 <= out.min() and out.max() <= 1.0 and (out >= as_float - 1e-6).all()
    out_u8 = np.asarray(jrender(images, arrays, color=(0, 255, 0), alpha=jnp.float32(0.5)))
    assert out_u8.dtype == np.uint8
    # bfloat16 images keep their dtype; one sketch broadcasts over a batch of images.
    bf = jnp.asarray(as_float, jnp.bfloat16)
    assert jrender(bf, arrays).dtype == jnp.bfloat16
    np.testing.assert_array_equal(np.asarray(jrender(images, to_arrays(sketches[0])))[0], u8[0])


def test_style_thickness_and_image_size_scaling():
    s = Sketch(points=[(50, 60)], arrows=[(20, 20, 200, 150)])
    a = to_arrays(s)
    base = np.asarray(_coverage(a, height=H, width=W))
    bigger = np.asarray(_coverage(a, height=H, width=W, style=Style(point_radius=8.0)))
    assert (bigger > 0.5).sum() > (base > 0.5).sum()
    thick = np.asarray(jax.jit(lambda t: coverage(a, H, W, thickness=t))(4.0))
    assert (thick > 0.5).sum() > (base > 0.5).sum()
    # A sketch in a 448 x 448 frame rendered at 224 x 224 lands at half its coordinates.
    s2 = Sketch(points=[(100, 120)], arrows=[(40, 40, 400, 300)])
    scaled = np.asarray(_coverage(to_arrays(s2, width=448, height=448), height=H, width=W))
    np.testing.assert_allclose(scaled, base, atol=1e-5)
    with pytest.raises(ValueError):
        Style(arc_span=400.0)


def test_draw_does_not_modify_its_input():
    img = np.random.default_rng(2).integers(0, 256, (H, W, 3), dtype=np.uint8)
    before = img.copy()
    out = draw(img, CASES["everything"])
    np.testing.assert_array_equal(img, before)
    assert out is not img and out.shape == img.shape and out.dtype == np.uint8
    assert (out != img).any()
    with pytest.raises(ValueError):
        draw(img.astype(np.float32), CASES["everything"])


def test_coverage_has_finite_gradients():
    # Not needed to train (sketches are data), but NaNs here would poison any loss that used them.
    a = to_arrays(CASES["everything"])
    coords = {
        k: jnp.asarray(getattr(a, k)) for k in ("boxes", "points", "star_points", "arrows", "rotations")
    }
    grads = jax.jit(jax.grad(lambda c: coverage(a.replace(**c), 64, 64).sum()))(coords)
    for k, g in grads.items():
        assert np.isfinite(np.asarray(g)).all(), k
