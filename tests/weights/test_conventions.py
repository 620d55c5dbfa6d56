"""The numerical conventions imported openpi weights rely on, checked with hand-computed values.

Each test names the convention (see the `sketcher_jax.weights` docstring); the expected numbers were
worked out by hand (formulas in the comments), not by running the code under test.
"""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sketcher_jax import flow
from sketcher_jax.models import SketcherModel, get_model_config
from sketcher_jax.models.gemma import (
    Attention,
    FeedForward,
    GemmaConfig,
    MixtureOfTransformers,
    RMSNorm,
    apply_rope,
)
from sketcher_jax.models.siglip import VisionConfig, VisionEncoder
from sketcher_jax.models.sketcher import posemb_sincos
from sketcher_jax.weights import mapping
from tests.weights._tiny import random_ours, tiny_forward

TINY = get_model_config("tiny")


def test_rmsnorm_one_plus_scale_fp32():
    # mean(x^2) = (1 + 4 + 9 + 16) / 4 = 7.5; 1/sqrt(7.5) = 0.36514837; y = x / sqrt(7.5) * (1 + scale)
    x = jnp.array([[1.0, 2.0, 3.0, 4.0]])
    scale = jnp.array([0.0, 0.5, -1.0, 1.0])
    y = RMSNorm().apply({"params": {"scale": scale}}, x)
    np.testing.assert_allclose(y, [[0.36514837, 1.0954451, 0.0, 2.9211870]], rtol=1e-6, atol=1e-7)
    # bf16 in -> bf16 out, statistics in fp32: the result is the fp32 value rounded once
    yb = RMSNorm().apply({"params": {"scale": scale}}, x.astype(jnp.bfloat16))
    assert yb.dtype == jnp.bfloat16
    np.testing.assert_array_equal(yb, jnp.asarray([[0.36514837, 1.0954451, 0.0, 2.9211870]], jnp.bfloat16))


def _attention(x, positions, dtype=jnp.float32):
    """One head, head_dim 2 on width 3: q = k = v = the first two features, out back into them."""
    cfg = GemmaConfig(width=3, depth=1, mlp_dim=1, num_heads=1, num_kv_heads=1, head_dim=2)
    proj = jnp.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])  # [D=3, H=2]
    params = {
        "q_einsum": proj[None],  # [N, D, H]
        "kv_einsum": jnp.stack([proj[None], proj[None]]),  # [2, K, D, H]
        "attn_vec_einsum": proj.T[None],  # [N, H, D]
    }
    mask = jnp.ones((1, x.shape[1], x.shape[1]), bool)
    (out,), _ = Attention([cfg], dtype=dtype, implementation="xla").apply(
        {"params": params}, [x], positions, mask, None, None
    )
    return out


def test_attention_scaled_by_head_dim_with_fp32_softmax():
    # tokens e0, e1 at position 0 (RoPE = identity): logits q0.k = [1, 0] * 2^-0.5 (head_dim 2, not width 3);
    # softmax -> [e^0.70711 / (e^0.70711 + 1), ...] = [0.66976155, 0.33023845]
    x = jnp.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    out = _attention(x, jnp.zeros((1, 2), jnp.int32))
    np.testing.assert_allclose(
        out[0], [[0.66976155, 0.33023845, 0.0], [0.33023845, 0.66976155, 0.0]], rtol=1e-6
    )
    # bf16: logits (256 + 1) / sqrt(2) vs (256 + 0.5) / sqrt(2) differ by 0.35355, which bf16 logits (step 1
    # at that size) cannot hold. fp32 logits + softmax: p = sigmoid(0.35355) = 0.58748, so feature 1 of
    # token 0 is 1 * p + 0.5 * (1 - p) = 0.79374 (bf16 logits would give 0.75 or 0.8655).
    xb = jnp.array([[[16.0, 1.0, 0.0], [16.0, 0.5, 0.0]]], jnp.bfloat16)
    outb = _attention(xb, jnp.zeros((1, 2), jnp.int32), dtype=jnp.bfloat16)
    assert abs(float(outb[0, 0, 1]) - 0.79374) < 0.004


def test_rope_half_split_max_wavelength_10000():
    # head_dim 4: frequencies 10000^(-0/4) = 1 and 10000^(-2/4) = 0.01; pairs are (x[i], x[i + 2]).
    # x = [1, 0, 0, 1] at position 1 -> [cos 1, -sin 0.01, sin 1, cos 0.01]
    x = jnp.array([1.0, 0.0, 0.0, 1.0]).reshape(1, 1, 1, 4)
    y = apply_rope(x, jnp.array([[1]]))
    np.testing.assert_allclose(y.reshape(-1), [0.54030231, -0.00999983, 0.84147098, 0.99995000], rtol=1e-6)
    np.testing.assert_array_equal(apply_rope(x, jnp.array([[0]])), x)


def test_rope_positions_are_cumsum_of_valid_minus_one():
    """A pad inside the text must not shift later tokens: [a b PAD c d e] == [a b c d e PAD] on valid ones."""
    model = SketcherModel(TINY)
    params = random_ours(mapping.our_abstract(TINY), seed=11)
    b = model.dummy_batch(2, 6)
    rng = np.random.default_rng(1)
    a, bb, c, d, e = rng.integers(7, 1024, 5)
    tokens = jnp.array([[a, bb, 0, c, d, e], [a, bb, c, d, e, 0]], jnp.int32)
    valid = jnp.array([[1, 1, 0, 1, 1, 1], [1, 1, 1, 1, 1, 0]], bool)
    img = jnp.asarray(rng.uniform(-1, 1, b.obs.images.shape[1:]), jnp.float32)
    state = jnp.asarray(rng.normal(size=b.obs.state.shape[1:]), jnp.float32)
    obs = b.obs.replace(
        images=jnp.stack([img, img]), tokens=tokens, input_mask=valid, state=jnp.stack([state, state])
    )
    x_t = jnp.broadcast_to(jnp.asarray(rng.normal(size=b.actions.shape[1:]), jnp.float32), b.actions.shape)
    text, v = tiny_forward(model)(params, obs, x_t, jnp.array([0.4, 0.4]))
    np.testing.assert_allclose(text[0, jnp.array([0, 1, 3, 4, 5])], text[1, :5], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(v[0], v[1], rtol=1e-5, atol=1e-5)


def test_geglu_gate_is_index_0_with_tanh_gelu():
    # width 1, mlp 1: out = linear * gelu_tanh(x * gate) * (x * up); gelu_tanh(1) = 0.84119199
    # (exact-erf GELU would be 0.84134475), gelu_tanh(2) = 1.95459769
    cfg = GemmaConfig(width=1, depth=1, mlp_dim=1, num_heads=1, num_kv_heads=1, head_dim=1)
    x = jnp.ones((1, 1, 1))

    def ff(gate, up, lin):
        p = {"gating_einsum": jnp.array([[[gate]], [[up]]]), "linear": jnp.array([[lin]])}
        return float(FeedForward(cfg).apply({"params": p}, x)[0, 0, 0])

    np.testing.assert_allclose(ff(1.0, 2.0, 3.0), 3 * 0.84119199 * 2, rtol=1e-6)  # 5.0471519
    np.testing.assert_allclose(ff(2.0, 1.0, 3.0), 3 * 1.95459769 * 1, rtol=1e-6)  # 5.8637931


def test_text_embeddings_scaled_by_sqrt_width_image_tokens_not():
    params = random_ours(mapping.our_abstract(TINY), seed=12)
    table = params["llm"]["input_embedding"]
    tokens = jnp.array([[5, 0, 1023]])
    mot = MixtureOfTransformers((TINY.backbone, TINY.expert), TINY.vocab_size)
    emb = mot.apply({"params": params["llm"]}, tokens, method=MixtureOfTransformers.embed)
    np.testing.assert_array_equal(emb[0], table[[5, 0, 1023]] * 8.0)  # sqrt(64) = 8

    model = SketcherModel(TINY)
    b = model.dummy_batch(1, 3)
    images = jnp.asarray(np.random.default_rng(2).uniform(-1, 1, b.obs.images.shape), jnp.float32)

    def run(m):
        prefix, _, _ = m.embed_prefix(images, b.obs.image_mask, tokens, b.obs.input_mask, b.obs.ar_mask)
        return prefix, m.img(images)

    prefix, img = nn.apply(run, model.module)({"params": params})
    n_img = TINY.image_tokens
    np.testing.assert_array_equal(prefix[:, :n_img], img)
    np.testing.assert_array_equal(prefix[:, n_img:], emb)


def test_siglip_layernorm_learned_posemb_no_pooling():
    # width 4, 2x2 patches per 32 px image, one block made the identity (zero output projections),
    # zero patch conv: tokens = head(encoder_norm(pos_embedding)).
    # LayerNorm([1, 2, 3, 4]): mean 2.5, var 1.25 -> [-1.34164079, -0.4472136, 0.4472136, 1.34164079];
    # LayerNorm([0, 0, 0, 2]): mean 0.5, var 0.75 -> [-0.57735027 x3, 1.73205081].
    cfg = VisionConfig(width=4, depth=1, mlp_dim=8, num_heads=1, patch_size=16, image_size=32)
    enc = VisionEncoder(cfg, out_width=4, scan=True)
    images = jnp.asarray(np.random.default_rng(3).uniform(-1, 1, (1, 2, 32, 32, 3)), jnp.float32)
    shapes = nn.unbox(jax.eval_shape(enc.init, jax.random.key(0), images)["params"])
    p = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)  # zero conv; zero-output (identity) block
    p["pos_embedding"] = np.array([[1, 2, 3, 4], [0, 0, 0, 2], [1, 2, 3, 4], [0, 0, 0, 2]], np.float32)
    p["encoder"]["encoder_norm"] = {
        "scale": np.array([1, 1, 1, 2], np.float32),
        "bias": np.zeros(4, np.float32),
    }
    p["head"] = {"kernel": np.eye(4, dtype=np.float32), "bias": np.array([0.5, 0, 0, 0], np.float32)}
    out = enc.apply({"params": p}, images)
    assert out.shape == (1, 2 * 4, 4)  # no pooling: every patch of both images is a token
    r0 = [-1.34164079 + 0.5, -0.4472136, 0.4472136, 2 * 1.34164079]
    r1 = [-0.57735027 + 0.5, -0.57735027, -0.57735027, 2 * 1.73205081]
    np.testing.assert_allclose(out[0], [r0, r1, r0, r1] * 2, rtol=1e-5, atol=1e-5)


def test_time_embedding_periods_4e3_to_4():
    # width 4: periods [4e-3, 4.0]; t = 0.001: angles [0.001 * 2pi / 4e-3, 0.001 * 2pi / 4] = [pi/2, 0.00157]
    emb = posemb_sincos(jnp.array([0.001, 1.0]), 4)
    np.testing.assert_allclose(emb[0], [1.0, 0.00157080, 0.0, 0.99999877], atol=1e-6)
    # t = 1: angles [500 pi, pi / 2]
    np.testing.assert_allclose(emb[1], [0.0, 1.0, 1.0, 0.0], atol=1e-3)


def test_action_head_mlp_on_action_and_time_with_swish():
    params = random_ours(mapping.our_abstract(TINY), seed=13)
    model = SketcherModel(TINY)
    rng = np.random.default_rng(4)
    state = rng.normal(size=(2, 16)).astype(np.float32)
    x_t = rng.normal(size=(2, 4, 16)).astype(np.float32)
    t = np.array([0.25, 0.75], np.float32)
    emb, ar = nn.apply(lambda m: m.embed_suffix(state, x_t, t), model.module)({"params": params})

    def dense(name, x):
        return x @ params[name]["kernel"] + params[name]["bias"]

    act = dense("action_in_proj", x_t)
    temb = np.broadcast_to(np.asarray(posemb_sincos(jnp.asarray(t), 32))[:, None], act.shape)
    h = dense("action_time_mlp_in", np.concatenate([act, temb], -1))
    want = dense("action_time_mlp_out", h / (1 + np.exp(-h)))  # swish(h) = h * sigmoid(h)
    np.testing.assert_allclose(emb[:, 1:], want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(emb[:, 0], dense("state_proj", state), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(ar, [True, True, False, False, False])  # state | first action | rest


def test_flow_convention():
    # t ~ Beta(1.5, 1) * 0.999 + 0.001: mean 0.6 * 0.999 + 0.001 = 0.6004; P(Beta <= 0.5) = 0.5^1.5 = 0.35355
    t = np.asarray(flow.sample_time(jax.random.key(0), 50_000))
    assert t.min() >= 0.001 and t.max() <= 1.0
    assert abs(t.mean() - 0.6004) < 0.006  # standard error 0.0012
    assert abs(np.mean((t - 0.001) / 0.999 <= 0.5) - 0.35355) < 0.01  # standard error 0.0021
    # x_t = t * noise + (1 - t) * a, u = noise - a: noise 1, a 3, t 0.25 -> x_t 2.5, u -2
    x_t, u = flow.noisy_actions(jnp.ones((1, 1, 1)), jnp.full((1, 1, 1), 3.0), jnp.array([0.25]))
    np.testing.assert_allclose([float(x_t[0, 0, 0]), float(u[0, 0, 0])], [2.5, -2.0])
    # Euler from t = 1 to 0 with 10 steps visits t = 1.0, 0.9, ..., 0.1: with v = t, x_0 = x_1 - 0.55
    x0 = flow.euler_integrate(
        lambda x, t: jnp.broadcast_to(t[:, None, None], x.shape), jnp.ones((1, 1, 1)), 10
    )
    np.testing.assert_allclose(float(x0[0, 0, 0]), 1.0 - 0.55, atol=1e-6)
    # the true velocity u = noise - a carries noise (t = 1) exactly to a (t = 0)
    x0 = flow.euler_integrate(lambda x, t: jnp.full_like(x, -2.0), jnp.ones((1, 1, 1)), 7)
    np.testing.assert_allclose(float(x0[0, 0, 0]), 3.0, atol=1e-6)
