"""Int8 weight-only inference (`models.quantize`, `Policy(quantize="int8")`): the rounding bound, which
parameters are quantised, the KV-cache equivalence under int8 weights and their distance to float."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sketcher_jax.agent import Policy, PolicyError
from sketcher_jax.checkpoints import flatten
from sketcher_jax.models.quantize import Int8Weight, qeinsum, quantize, quantize_params
from sketcher_jax.text import Tokenizer
from tests.models._helpers import PREFIX, prefix_obs
from tests.models.test_model import _cached_vs_full, _close, _logits

# int8 against fp32 weights, relative to the largest logit: measured 0.6-2.2 % on the CPU for `tiny`
INT8_FP32_RTOL = 3e-2


def weight_bytes(params) -> int:
    """Bytes of all leaves (int8 values and their scales included)."""
    return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(params))


def test_int8_rounding_is_within_half_a_step_per_channel():
    w = np.random.default_rng(0).normal(size=(3, 16, 8)).astype(np.float32)
    w[1, :, 2] = 0.0  # an all-zero output channel keeps a finite scale
    qw = quantize(jnp.asarray(w), axes=(-2,))
    assert qw.q.dtype == jnp.int8 and qw.scale.shape == (3, 1, 8) and qw.shape == w.shape
    assert np.all(np.abs(np.asarray(qw.q)) <= 127) and float(qw.scale[1, 0, 2]) == 1.0
    err = np.abs(np.asarray(qw.q, np.float32) * np.asarray(qw.scale) - w)
    assert np.all(err <= np.asarray(qw.scale) / 2 + 1e-7)


# The Gemma trunk's products: (spec, x shape, w shape, w's contracted axes), as in models/gemma.py.
PRODUCTS = [
    ("BTD,NDH->BTNH", (2, 3, 8), (4, 8, 5), (-2,)),
    ("BSD,CKDH->CBSKH", (2, 3, 8), (2, 1, 8, 5), (-2,)),
    ("BTNH,NHD->BTD", (2, 3, 4, 5), (4, 5, 8), (-3, -2)),
    ("BTD,CDF->CBTF", (2, 3, 8), (2, 8, 6), (-2,)),
    ("BTF,FD->BTD", (2, 3, 6), (6, 8), (-2,)),
    ("BTD,VD->BTV", (2, 3, 8), (7, 8), (-1,)),
]


@pytest.mark.parametrize("spec, x_shape, w_shape, axes", PRODUCTS)
def test_qeinsum_rescales_the_output_as_the_dequantised_matrix_would(spec, x_shape, w_shape, axes):
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=x_shape), jnp.float32)
    w = jnp.asarray(rng.normal(size=w_shape), jnp.float32)
    qw = quantize(w, axes)
    want = jnp.einsum(spec, x, qw.q.astype(jnp.float32) * qw.scale)
    got = jax.jit(qeinsum, static_argnums=(0, 3))(spec, x, qw, jnp.float32)
    assert got.shape == want.shape and got.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(
        np.asarray(qeinsum(spec, x, w, jnp.float32)), np.asarray(jnp.einsum(spec, x, w))
    )
    assert qeinsum(spec, x.astype(jnp.bfloat16), qw, jnp.bfloat16).dtype == jnp.bfloat16


def test_qeinsum_refuses_a_product_over_other_axes_than_the_scale():
    qw = quantize(jnp.ones((8, 5)), axes=(-2,))  # scale per column: [1, 5]
    with pytest.raises(ValueError, match="contracts other axes of w than its scale"):
        qeinsum("BD,HD->BH", jnp.ones((2, 5)), qw, jnp.float32)


@pytest.fixture(scope="module")
def full(model, params, batch):
    """The float model's logits of one full forward [B, L', V]."""
    hidden, _ = jax.jit(model.forward)(params, batch.obs, batch.actions, jnp.ones((2,)))
    return np.asarray(_logits(model, params, hidden))


@pytest.fixture(scope="module")
def policies(model, params):
    max_len = model.config.image_tokens + 64
    return (
        Policy(model, params, Tokenizer(), max_len=max_len),
        Policy(model, params, Tokenizer(), max_len=max_len, quantize="int8"),
    )


def test_int8_covers_every_trunk_matrix_of_both_streams_and_nothing_else(policies):
    fp, q8 = policies
    flat = flatten(q8.params)
    quantised = {p for p, v in flat.items() if isinstance(v, Int8Weight)}
    names = {p.split("/")[-1] for p in quantised}
    assert names == {
        "input_embedding",
        *(f"{n}{s}" for n in ("q_einsum", "kv_einsum", "attn_vec_einsum") for s in ("", "_1")),
        "gating_einsum",
        "linear",
    }
    assert {p for p in quantised if "/mlp_1/" in p}  # the action expert's MLP too
    assert all(p.startswith("llm/") for p in quantised)
    untouched = {p: v for p, v in flat.items() if p not in quantised}
    assert all("norm" in p or not p.startswith("llm/") for p in untouched)  # vision, heads, norms
    assert weight_bytes(q8.params) < 0.7 * weight_bytes(fp.params)
    with pytest.raises(ValueError, match="no Gemma trunk matrices"):
        quantize_params({"img": flatten(fp.params["img"])})


def test_int8_policy_decodes_like_its_own_forward_and_near_the_float_model(policies, batch, full):
    """Under int8 weights the KV-cache decode still equals the full forward (same weights, fp32
    tolerance), and both stay within `INT8_FP32_RTOL` of the float model's logits and action chunk."""
    fp, q8 = policies
    model, qp = q8.model, q8.params
    hidden, _ = jax.jit(model.forward)(qp, batch.obs, batch.actions, jnp.ones((2,)))
    full_q8 = np.asarray(_logits(model, qp, hidden))
    for cached, (want, want_fp) in _cached_vs_full(model, qp, batch, full_q8, full):
        _close(cached, want)
        _close(cached, want_fp, rtol=INT8_FP32_RTOL)
    gate = batch.obs.tokens[np.arange(2), np.asarray(PREFIX)]
    noise = jax.random.normal(jax.random.key(3), batch.actions.shape)
    chunks = []
    for p in (fp, q8):
        cache, _ = p.model.prefill(p.params, prefix_obs(batch.obs, PREFIX), 4)
        _, cache = p.model.decode_step(p.params, cache, gate)
        chunks.append(p.model.sample_actions(p.params, cache, batch.obs.state, noise=noise, num_steps=2))
    _close(chunks[1], chunks[0], rtol=INT8_FP32_RTOL)


def test_unknown_quantize_mode_is_a_policy_error(model, params):
    with pytest.raises(PolicyError, match=r"quantize must be one of \(None, 'int8'\), got 'int4'"):
        Policy(model, params, Tokenizer(), max_len=model.config.image_tokens + 64, quantize="int4")
