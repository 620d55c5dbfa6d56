"""The jitted train step: augmentation + rendering inside the step, loss goes down, EMA, determinism."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import stage3
from sketcher_jax.data import SampleBuilder, SampleConfig, model_batch
from sketcher_jax.models import SketcherModel, get_model_config
from sketcher_jax.text import SequenceBuilder, Tokenizer
from tests.data import _synthetic as synthetic
from train.optimizer import make_optimizer
from train.step import StepConfig, augmented_batch, init_state, make_train_step

B, L = 4, 200


@pytest.fixture(scope="module")
def model():
    return SketcherModel(get_model_config("tiny"))


def raw_batch(model):
    """2 reasoning + 2 action samples of a synthetic episode, built by the data package."""
    c = model.config
    seq = SequenceBuilder(
        Tokenizer(),
        max_len=c.image_tokens + L + 1 + c.action_horizon,
        tokens_per_image=c.vision.num_patches,
        action_tokens=1 + c.action_horizon,
    )
    cfg = SampleConfig(
        action_horizon=c.action_horizon, image_size=c.vision.image_size, action_dim=c.action_dim
    )
    reasoning, action = SampleBuilder(seq, cfg).episode_samples(synthetic.episode(0))
    picked = [reasoning[0], action[3], reasoning[1], action[20]]
    return {k: np.stack([x[k] for x in picked]) for k in picked[0]}


def test_augmented_batch_renders_the_sketch_into_the_reference_slot(model):
    raw = raw_batch(model)
    assert raw["images"].shape == (B, 3, 64, 64, 3) and raw["sketch_valid"].any()
    plain = model_batch(raw)
    same = augmented_batch(raw, jax.random.key(0), StepConfig(perturb=False))
    np.testing.assert_array_equal(np.asarray(same.obs.images), np.asarray(plain.obs.images))
    drawn = np.asarray(plain.obs.images[:, 2])
    reference = raw["images"][:, 2].astype(np.float32) / 127.5 - 1.0
    valid = raw["sketch_valid"]
    assert (np.abs(drawn - reference).max(axis=(1, 2, 3)) > 0.1)[valid].all()  # sketch drawn
    moved = augmented_batch(raw, jax.random.key(0), StepConfig(perturb=True, point_radius=8.0))
    assert np.abs(np.asarray(moved.obs.images[:, 2]) - drawn)[valid].max() > 0.1  # and perturbed
    np.testing.assert_array_equal(np.asarray(moved.obs.images[:, :2]), np.asarray(plain.obs.images[:, :2]))


def test_train_step_learns_and_is_deterministic(model):
    cfg = stage3.get_config("tiny")
    cfg.optimizer.lr.llm = cfg.optimizer.lr.expert = 1e-3
    cfg.optimizer.warmup_fraction = 0.0
    tx, _ = make_optimizer(cfg, total_steps=40)
    step = jax.jit(make_train_step(model, tx, StepConfig(ema_decay=0.9)), donate_argnums=0)
    raw = jax.tree.map(jnp.asarray, raw_batch(model))
    losses = []
    state = init_state(model, tx, jax.random.key(0), ema=True)
    for _ in range(40):
        state, m = step(state, raw, jax.random.key(1))
        losses.append(float(m["loss"]))
    assert int(state.step) == 40
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])
    assert np.isfinite(float(m["grad_norm"]))
    # EMA lags the params but is close
    diff = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), state.params, state.ema_params)
    assert 0 < max(jax.tree.leaves(diff)) < 1.0
    # same inputs, same keys -> bitwise same losses
    state2 = init_state(model, tx, jax.random.key(0), ema=True)
    again = []
    for _ in range(3):
        state2, m = step(state2, raw, jax.random.key(1))
        again.append(float(m["loss"]))
    assert again == losses[:3]
