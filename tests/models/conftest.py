"""Shared tiny model, parameters and a mixed reasoning/action batch for the model tests."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sketcher_jax.models import Batch, SketcherModel, get_model_config

L = 12


@pytest.fixture(scope="session")
def model():
    return SketcherModel(get_model_config("tiny"))


@pytest.fixture(scope="session")
def params(model):
    return model.init(jax.random.key(0))


@pytest.fixture(scope="session")
def batch(model):
    """Sample 0: prefix(5) <BOR> r r r <EOR> pad pad; sample 1: prefix(6) <BOA> pad; 5 action dims."""
    c = model.config
    rng = np.random.default_rng(0)
    B = 2
    tokens = rng.integers(7, c.vocab_size, (B, L)).astype(np.int32)
    tokens[0, 5], tokens[0, 9], tokens[1, 6] = c.bor_id, c.eor_id, c.boa_id
    valid = np.zeros((B, L), bool)
    valid[0, :10] = valid[1, :7] = True
    ar = np.zeros((B, L), bool)
    ar[0, 5:10] = ar[1, 6] = True
    tokens = np.where(valid, tokens, c.pad_id)
    action_mask = np.zeros((B, c.action_horizon, c.action_dim), bool)
    action_mask[1, :, :5] = True
    dummy = model.dummy_batch(B, L)
    obs = dummy.obs.replace(
        images=jnp.asarray(rng.uniform(-1, 1, dummy.obs.images.shape), jnp.float32),
        tokens=jnp.asarray(tokens),
        input_mask=jnp.asarray(valid),
        ar_mask=jnp.asarray(ar),
        state=jnp.asarray(rng.normal(size=dummy.obs.state.shape), jnp.float32),
    )
    return Batch(
        obs=obs,
        loss_mask=jnp.asarray(ar),  # targets: gate + reasoning tokens (+ <EOR>)
        actions=jnp.asarray(rng.normal(size=dummy.actions.shape), jnp.float32),
        action_mask=jnp.asarray(action_mask),
    )
