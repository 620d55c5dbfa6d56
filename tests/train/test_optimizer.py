"""Optimiser recipe: per-group learning rates, frozen groups without state (and outside the clipping
norm), schedules, accumulation."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from configs import stage2, stage3
from sketcher_jax.models import SketcherModel, get_model_config
from sketcher_jax.models.sketcher import param_groups
from train.optimizer import make_optimizer, make_schedule


@pytest.fixture(scope="module")
def params():
    return SketcherModel(get_model_config("tiny")).init(jax.random.key(0))


def test_groups_cover_the_model(params):
    groups = param_groups(params)
    assert set(jax.tree.leaves(groups)) == {"vision", "llm", "expert"}
    assert groups["img"]["patch_embed"]["kernel"] == "vision"
    layers = groups["llm"]["layers"]
    assert layers["attn"]["q_einsum"] == "llm" and layers["attn"]["q_einsum_1"] == "expert"
    assert groups["llm"]["input_embedding"] == "llm" and groups["llm"]["final_norm_1"]["scale"] == "expert"
    assert groups["action_out_proj"]["kernel"] == "expert"


def test_stage3_vision_frozen_without_state(params):
    cfg = stage3.get_config("tiny")
    cfg.optimizer.frozen = ("vision",)  # the pi0 recipe (from-scratch variants train every group)
    cfg.optimizer.warmup_fraction = 0.0
    tx, schedules = make_optimizer(cfg, total_steps=100)
    assert set(schedules) == {"llm", "expert"}
    state = tx.init(params)
    n_params = sum(x.size for x in jax.tree.leaves(params))
    n_vision = sum(x.size for x in jax.tree.leaves(params["img"]))
    n_state = sum(x.size for x in jax.tree.leaves(state) if hasattr(x, "size") and x.ndim > 0)
    assert n_state == 2 * (n_params - n_vision)  # Adam mu + nu for trained parts only
    grads = jax.tree.map(jnp.ones_like, params)
    updates, _ = tx.update(grads, state, params)
    assert all(float(jnp.abs(u).max()) == 0 for u in jax.tree.leaves(updates["img"]))
    assert float(jnp.abs(updates["llm"]["input_embedding"]).max()) > 0


def test_clipping_measures_trained_groups_only(params):
    """A huge gradient on the frozen vision group leaves the trained groups' update unchanged (before
    the fix it entered the global norm: the trained gradients were scaled down to Adam's eps)."""
    cfg = stage3.get_config("tiny")
    cfg.optimizer.frozen, cfg.optimizer.clip_norm, cfg.optimizer.warmup_fraction = ("vision",), 1.0, 0.0
    tx, _ = make_optimizer(cfg, total_steps=10)
    state = tx.init(params)
    grads = jax.tree.map(jnp.ones_like, params)
    huge = {**grads, "img": jax.tree.map(lambda g: 1e6 * g, grads["img"])}
    plain, _ = tx.update(grads, state, params)
    loud, _ = tx.update(huge, state, params)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(loud)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(jnp.abs(plain["llm"]["input_embedding"]).max()) > 0


def test_per_group_learning_rates(params):
    cfg = stage3.get_config("tiny")
    cfg.optimizer.clip_norm = 0.0
    cfg.optimizer.weight_decay = 0.0
    cfg.optimizer.warmup_fraction = 0.0
    cfg.optimizer.lr.llm, cfg.optimizer.lr.expert = 1e-5, 1e-4  # the paper's stage-3 rates
    tx, _ = make_optimizer(cfg, total_steps=10)
    grads = jax.tree.map(jnp.ones_like, params)
    updates, _ = tx.update(grads, tx.init(params), params)
    # First Adam step with unit gradients moves each weight by -lr (up to eps).
    np.testing.assert_allclose(updates["llm"]["input_embedding"], -1e-5, rtol=1e-3)
    np.testing.assert_allclose(updates["action_out_proj"]["kernel"], -1e-4, rtol=1e-3)


def test_schedules():
    constant = make_schedule(1.0, 100, 0.05, "constant")
    assert float(constant(0)) == 0.0 and float(constant(5)) == 1.0 and float(constant(99)) == 1.0
    cosine = make_schedule(1.0, 100, 0.03, "cosine")
    assert float(cosine(3)) == pytest.approx(1.0) and float(cosine(100)) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="optimizer.schedule"):
        make_schedule(1.0, 10, 0.1, "linear")


def test_accumulation_and_bad_groups(params):
    cfg = stage2.get_config("tiny")
    cfg.grad_accumulation = 2
    cfg.optimizer.warmup_fraction = 0.0
    tx, _ = make_optimizer(cfg, total_steps=10)
    assert isinstance(tx, optax.MultiSteps)
    state = tx.init(params)
    grads = jax.tree.map(jnp.ones_like, params)
    updates, state = tx.update(grads, state, params)
    assert float(jnp.abs(updates["llm"]["input_embedding"]).max()) == 0.0  # accumulating
    updates, state = tx.update(grads, state, params)
    assert float(jnp.abs(updates["llm"]["input_embedding"]).max()) > 0.0  # applied on the 2nd
    cfg.optimizer.frozen = ("vision", "decoder")
    with pytest.raises(ValueError, match="unknown groups \\['decoder'\\]"):
        make_optimizer(cfg, total_steps=10)
