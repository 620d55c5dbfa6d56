"""perturb: IoU floor over >= 10,000 draws, discs, anchors, masks, bounds, determinism, jit/vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sketcher_jax.sketch import Rotation, Sketch, SketchSpec, to_arrays
from sketcher_jax.sketch.perturb import box_iou, perturb

SPEC = SketchSpec(
    max_boxes=4, max_points=4, max_star_points=2, max_arrows=2, max_jagged_arrows=2, max_rotations=2
)
SKETCH = Sketch(
    boxes=[(50, 50, 150, 120), (0, 0, 10, 8), (200, 190, 224, 224)],
    points=[(60, 70), (223, 1)],
    star_points=[(120, 100)],
    arrows=[(60, 70, 120, 100)],
    jagged_arrows=[(223, 1, 180, 40.5)],
    rotations=[Rotation("z", "ccw", (120, 100)), Rotation("y", "cw", (5, 200))],
)
ARRAYS = to_arrays(SKETCH, SPEC)
N = 10_000
RADIUS = 6.0


@pytest.fixture(scope="module")
def draws():
    fn = jax.jit(jax.vmap(lambda k: perturb(k, ARRAYS, min_iou=0.8, point_radius=RADIUS)))
    return jax.tree.map(np.asarray, fn(jax.random.split(jax.random.key(0), N)))


def test_box_iou_floor_and_spread(draws):
    iou = np.asarray(box_iou(jnp.asarray(draws.boxes[:, :3]), jnp.asarray(ARRAYS.boxes[None, :3])))
    assert iou.min() >= 0.8 - 1e-6
    assert iou.mean(axis=0).max() < 0.9  # well below 1: the boxes really move
    assert (iou > 0.999).mean() < 0.01


def test_points_in_disc_and_uniform(draws):
    d = draws.points[:, 0] - ARRAYS.points[0]
    r = np.linalg.norm(d, axis=-1)
    assert r.max() <= RADIUS + 1e-4
    # uniform in the disc: P(r < R/2) = 1/4, mean displacement ~ 0
    assert abs((r < RADIUS / 2).mean() - 0.25) < 0.02
    assert np.abs(d.mean(0)).max() < 0.15


def test_anchors_follow_their_point_exactly(draws):
    p_delta = draws.points[:, 0] - ARRAYS.points[0]
    star_delta = draws.star_points[:, 0] - ARRAYS.star_points[0]
    np.testing.assert_allclose(draws.arrows[:, 0, :2] - ARRAYS.arrows[0, :2], p_delta, atol=1e-4)
    np.testing.assert_allclose(draws.arrows[:, 0, 2:] - ARRAYS.arrows[0, 2:], star_delta, atol=1e-4)
    # rotations are sorted by key: y_cw (free) comes before z_ccw (anchored to the star)
    np.testing.assert_allclose(draws.rotations[:, 1] - ARRAYS.rotations[1], star_delta, atol=1e-4)
    # jagged arrow start is anchored to point 1 at the border; its end is free and jittered
    np.testing.assert_allclose(draws.jagged_arrows[:, 0, :2], draws.points[:, 1], atol=1e-4)
    free = np.linalg.norm(draws.jagged_arrows[:, 0, 2:] - ARRAYS.jagged_arrows[0, 2:], axis=-1)
    assert free.max() <= RADIUS + 1e-4 and free.mean() > 1.0


def test_masked_slots_unchanged(draws):
    for name, mask in [
        ("boxes", ARRAYS.box_mask),
        ("points", ARRAYS.point_mask),
        ("arrows", ARRAYS.arrow_mask),
        ("rotations", ARRAYS.rotation_mask),
    ]:
        moved = getattr(draws, name)[:, ~mask]
        np.testing.assert_array_equal(moved, np.broadcast_to(getattr(ARRAYS, name)[~mask], moved.shape))
    np.testing.assert_array_equal(draws.rotation_kind[0], ARRAYS.rotation_kind)


def test_inside_image(draws):
    for name in ["boxes", "points", "star_points", "arrows", "jagged_arrows", "rotations"]:
        xy = getattr(draws, name).reshape(N, -1, 2)
        assert xy.min() >= 0 and (xy <= ARRAYS.image_size).all(), name
    b = draws.boxes[:, :3]
    assert (b[..., 2] > b[..., 0]).all() and (b[..., 3] > b[..., 1]).all()


def test_deterministic_per_key_and_jit_matches_eager():
    k = jax.random.key(42)
    eager = perturb(k, ARRAYS)
    jitted = jax.jit(perturb)(k, ARRAYS)
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
    other = perturb(jax.random.key(43), ARRAYS)
    assert not np.allclose(np.asarray(eager.boxes), np.asarray(other.boxes))


def test_bad_arguments():
    with pytest.raises(ValueError, match="min_iou"):
        perturb(jax.random.key(0), ARRAYS, min_iou=1.5)
    batched = jax.tree.map(lambda x: np.stack([x, x]), ARRAYS)
    with pytest.raises(ValueError, match="vmap it"):
        perturb(jax.random.key(0), batched)
