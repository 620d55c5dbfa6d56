"""Model equivalences (KV cache vs full forward, cached vs uncached action sampling), masks, losses."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.sharding import PartitionSpec as P

from sketcher_jax import flow, losses
from sketcher_jax.models import get_model_config
from tests.models._helpers import PREFIX, prefix_obs

RTOL = 1e-5


def _logits(model, params, hidden):
    return model.module.apply({"params": params}, hidden, method=lambda m, h: m.logits(h))


@pytest.fixture(scope="module")
def full(model, params, batch):
    hidden, _ = jax.jit(model.forward)(params, batch.obs, batch.actions, jnp.ones((2,)))
    return np.asarray(_logits(model, params, hidden))


def _close(a, b, rtol=RTOL):
    a, b = np.asarray(a), np.asarray(b)
    scale = max(np.abs(b).max(), 1e-6)
    assert np.abs(a - b).max() <= rtol * scale, np.abs(a - b).max() / scale


def _cached_vs_full(model, params, batch, *fulls):
    """[(cached logits, [the same logits of each full forward in `fulls`])]: the prefill's gate logits,
    then those after each token fed to decode_step (sample 0 decodes <BOR> r r r, sample 1 <BOA>; only
    rows where the token is valid)."""
    cache, gate = jax.jit(model.prefill, static_argnums=2)(params, prefix_obs(batch.obs, PREFIX), 8)
    rows, last = np.arange(2), np.asarray(PREFIX) - 1
    pairs = [(gate, [f[rows, last][:, [model.config.bor_id, model.config.boa_id]] for f in fulls])]
    step = jax.jit(model.decode_step)
    tokens = np.asarray(batch.obs.tokens)
    for i in range(1, 5):
        logits, cache = step(params, cache, jnp.asarray(tokens[rows, last + i]))
        valid = [0] if i > 1 else [0, 1]
        pairs.append((np.asarray(logits)[valid], [f[valid, last[valid] + i] for f in fulls]))
    return pairs


def test_cached_decoding_matches_full_forward(model, params, batch, full):
    """prefill + decode_step token by token == logits of one full forward (fp32)."""
    for cached, (want,) in _cached_vs_full(model, params, batch, full):
        _close(cached, want)


# bfloat16 compute with fp32 weights (as `pi0` / `small` run). Tolerances relative to the largest logit:
# on the CPU cached and full bfloat16 logits agree exactly and differ from fp32 by <= 1.4 %; a decode step
# one RoPE position off moves them by 4-6 %, a prefix key dropped from the cache by 1-3 %.
BF16_RTOL = 1e-2  # cached vs full forward, both bfloat16 (about 2.5 bf16 ulps; other backends round apart)
BF16_FP32_RTOL = 3e-2  # cached bfloat16 vs the fp32 full forward


def test_cached_decoding_matches_full_forward_bf16(model, params, batch, full):
    """The KV-cache equivalence in bfloat16: prefill + decode_step == one full bfloat16 forward within
    `BF16_RTOL`, == the fp32 forward within `BF16_FP32_RTOL`, with the same gate and greedy tokens."""
    bf16 = type(model)(model.config.replace(dtype="bfloat16"))
    hidden, _ = jax.jit(bf16.forward)(params, batch.obs, batch.actions, jnp.ones((2,)))
    assert hidden.dtype == jnp.bfloat16
    full_bf16 = np.asarray(_logits(bf16, params, hidden))
    for cached, (want, want_fp32) in _cached_vs_full(bf16, params, batch, full_bf16, full):
        _close(cached, want, rtol=BF16_RTOL)
        _close(cached, want_fp32, rtol=BF16_FP32_RTOL)
        np.testing.assert_array_equal(np.argmax(cached, -1), np.argmax(want_fp32, -1))


def test_sample_actions_cached_equals_recomputed(model, params, batch):
    obs_gate = prefix_obs(batch.obs, PREFIX, extra=1)  # prefix + gate token
    cache, _ = model.prefill(params, prefix_obs(batch.obs, PREFIX), 4)
    gate = batch.obs.tokens[np.arange(2), np.asarray(PREFIX)]
    _, cache = model.decode_step(params, cache, gate)
    noise = jax.random.normal(jax.random.key(3), batch.actions.shape)
    cached = jax.jit(lambda p, c, s, n: model.sample_actions(p, c, s, noise=n, num_steps=3))(
        params, cache, batch.obs.state, noise
    )
    uncached = model.sample_actions_uncached(params, obs_gate, noise, num_steps=3)
    _close(cached, uncached)
    assert cached.shape == (2, model.config.action_horizon, model.config.action_dim)


def test_unrolled_layers_decode_like_the_scanned_stack(model, params, batch, full):
    """The policy's inference layout (`Policy(unroll_layers=True)`: scan=False, the stacked layers split,
    each decode step writing its layer's rows of the KV buffer in place) gives the scanned model's
    logits token by token and its action chunk."""
    from sketcher_jax.agent import Policy
    from sketcher_jax.text import Tokenizer

    policy = Policy(model, params, Tokenizer(), max_len=model.config.image_tokens + 64)
    unrolled, split = policy.model, policy.params
    assert not unrolled.config.scan and "layers_0" in split["llm"] and "layers" not in split["llm"]
    for cached, (want,) in _cached_vs_full(unrolled, split, batch, full):
        _close(cached, want)
    cache, _ = model.prefill(params, prefix_obs(batch.obs, PREFIX), 4)
    ucache, _ = unrolled.prefill(split, prefix_obs(batch.obs, PREFIX), 4)
    gate = batch.obs.tokens[np.arange(2), np.asarray(PREFIX)]
    noise = jax.random.normal(jax.random.key(3), batch.actions.shape)
    chunks = [
        m.sample_actions(p, m.decode_step(p, c, gate)[1], batch.obs.state, noise=noise, num_steps=2)
        for m, p, c in ((model, params, cache), (unrolled, split, ucache))
    ]
    _close(chunks[1], chunks[0])


def test_prefix_does_not_see_suffix(model, params, batch):
    """Changing reasoning tokens and actions leaves the prefix outputs unchanged."""
    fwd = jax.jit(model.forward)
    h1, _ = fwd(params, batch.obs, batch.actions, jnp.ones((2,)))
    tokens = batch.obs.tokens.at[0, 7:9].set(11)
    h2, _ = fwd(params, batch.obs.replace(tokens=tokens), batch.actions + 1.0, jnp.full((2,), 0.3))
    np.testing.assert_allclose(np.asarray(h1[0, :7]), np.asarray(h2[0, :7]), rtol=1e-5, atol=1e-6)
    assert np.abs(np.asarray(h1[0, 7:10] - h2[0, 7:10])).max() > 1e-4  # later tokens do see them


def test_state_token_does_not_see_actions(model, params, batch):
    """The state token's output (and so the velocity of nothing else) is independent of the actions;
    each action token's velocity depends on the other actions (one bidirectional block)."""

    def suffix(actions):
        def run(m):
            o = batch.obs
            prefix, valid, ar = m.embed_prefix(o.images, o.image_mask, o.tokens, o.input_mask, o.ar_mask)
            emb, sar = m.embed_suffix(o.state, actions, jnp.ones((2,)))
            valid = jnp.concatenate([valid, jnp.ones((2, emb.shape[1]), bool)], 1)
            ar = jnp.concatenate([ar, jnp.broadcast_to(sar, (2, emb.shape[1]))], 1)
            from sketcher_jax.models.sketcher import prefix_lm_mask

            (_, out), _ = m.trunk([prefix, emb], jnp.cumsum(valid, 1) - 1, prefix_lm_mask(valid, ar))
            return out

        return np.asarray(model.module.apply({"params": params}, method=run))

    a = suffix(batch.actions)
    b = suffix(batch.actions.at[:, -1].add(5.0))
    np.testing.assert_allclose(a[:, 0], b[:, 0], rtol=1e-5, atol=1e-6)  # state token
    assert np.abs(a[:, 1] - b[:, 1]).max() > 1e-4  # first action sees the last one


def test_reasoning_token_does_not_see_later_tokens(model, params, batch, full):
    tokens = batch.obs.tokens.at[0, 8].set(12)
    hidden, _ = model.forward(params, batch.obs.replace(tokens=tokens), batch.actions, jnp.ones((2,)))
    changed = np.asarray(_logits(model, params, hidden))
    np.testing.assert_allclose(changed[0, :8], full[0, :8], rtol=1e-5, atol=1e-5)
    assert np.abs(changed[0, 8] - full[0, 8]).max() > 1e-4


def test_gate_only_bor_or_boa(model, params, batch):
    cache, gate_logits = model.prefill(params, prefix_obs(batch.obs, PREFIX), 2)
    assert gate_logits.shape == (2, 2)
    choice = model._gate_choice(gate_logits)
    assert set(np.asarray(choice).tolist()) <= {model.config.bor_id, model.config.boa_id}


def test_flow_matching_hand_computed():
    actions = jnp.array([[[1.0, 2.0]]])
    noise = jnp.array([[[3.0, -1.0]]])
    x_t, u = flow.noisy_actions(noise, actions, jnp.array([0.25]))
    np.testing.assert_allclose(x_t, [[[0.25 * 3 + 0.75 * 1, 0.25 * -1 + 0.75 * 2]]])
    np.testing.assert_allclose(u, [[[2.0, -3.0]]])
    v = jnp.array([[[2.5, 0.0]]])
    loss, n = losses.flow_matching_loss(v, u, jnp.array([[[True, False]]]))
    assert float(loss) == pytest.approx(0.25) and float(n) == 1.0  # only dim 0: (2.5 - 2)^2
    t = flow.sample_time(jax.random.key(0), 20_000)
    assert float(t.min()) >= 0.001 and float(t.max()) <= 1.0
    assert float(t.mean()) == pytest.approx(0.001 + 0.999 * 0.6, abs=0.01)  # Beta(1.5, 1) mean 0.6


def test_chunked_cross_entropy_matches_direct():
    rng = np.random.default_rng(0)
    h = jnp.asarray(rng.normal(size=(2, 7, 8)), jnp.float32)
    emb = jnp.asarray(rng.normal(size=(11, 8)), jnp.float32)
    y = jnp.asarray(rng.integers(0, 11, (2, 7)))
    w = jnp.asarray(rng.integers(0, 2, (2, 7)), jnp.float32)
    ce, correct, _ = losses.chunked_cross_entropy(h, emb, y, w, chunk=3)
    logits = jnp.einsum("btd,vd->btv", h, emb)
    direct = optax.softmax_cross_entropy_with_integer_labels(logits, y)
    np.testing.assert_allclose(ce, jnp.sum(direct * w), rtol=1e-5)
    np.testing.assert_allclose(correct, jnp.sum((logits.argmax(-1) == y) * w))


def test_overfit_one_batch(model, params, batch):
    """Both loss terms drop clearly on a single batch within a few hundred steps."""
    opt = optax.adam(3e-3)

    @jax.jit
    def step(p, s, k):
        (loss, m), g = jax.value_and_grad(model.loss, has_aux=True)(p, batch, k)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, m

    p, s = params, opt.init(params)
    first = None
    for i in range(200):
        p, s, m = step(p, s, jax.random.key(i % 4))  # few noise draws: a fixed regression target set
        first = first or {k: float(v) for k, v in m.items()}
    last = {k: float(v) for k, v in m.items()}
    assert last["text_loss"] < 0.1 * first["text_loss"]
    assert last["action_loss"] < 0.5 * first["action_loss"]
    assert last["gate_accuracy"] == 1.0 and last["token_accuracy"] == 1.0


def test_knowledge_insulation_keeps_the_action_loss_out_of_the_backbone(model, params, batch):
    """With `knowledge_insulation` the forward pass is unchanged, the flow-matching loss has no gradient in
    the vision tower or the backbone (only in the expert and the action head), and every other gradient
    is the plain model's."""
    from sketcher_jax.models import LossWeights, SketcherModel
    from sketcher_jax.models.sketcher import param_groups

    insulated = SketcherModel(model.config.replace(knowledge_insulation=True))
    groups = jax.tree.leaves(param_groups(params))

    def grads(m):
        def loss(p, text, action):
            return m.loss(p, batch, jax.random.key(2), LossWeights(text=text, action=action))[0]

        fn = jax.jit(lambda p: [jax.value_and_grad(loss)(p, *w) for w in ((0.0, 1.0), (1.0, 0.0))])
        return [(float(v), jax.tree.leaves(g)) for v, g in fn(params)]

    (act, act_g), (txt, txt_g) = grads(model)
    (act_i, act_gi), (txt_i, txt_gi) = grads(insulated)
    np.testing.assert_allclose([act_i, txt_i], [act, txt], rtol=1e-6)
    for group, a, ai, t, ti in zip(groups, act_g, act_gi, txt_g, txt_gi, strict=True):
        np.testing.assert_allclose(np.asarray(ti), np.asarray(t), rtol=1e-4, atol=1e-6)
        if group == "expert":
            np.testing.assert_allclose(np.asarray(ai), np.asarray(a), rtol=1e-4, atol=1e-6)
        else:
            assert not np.any(np.asarray(ai)), group
    assert any(np.abs(np.asarray(a)).max() > 0 for g, a in zip(groups, act_g) if g != "expert")


def test_bad_config_values():
    tiny = get_model_config("tiny")
    with pytest.raises(ValueError, match="remat"):
        tiny.replace(remat="sometimes")
    with pytest.raises(ValueError, match="boa_id=5000 outside vocab_size=1024"):
        tiny.replace(boa_id=5000)
    with pytest.raises(ValueError, match="shared attention|share attention"):
        tiny.replace(expert=tiny.expert.__class__(32, 2, 64, 4, 1, 32))
    with pytest.raises(ValueError, match="unknown model variant 'huge'"):
        get_model_config("huge")


@pytest.fixture(scope="module")
def eight(model, params, batch):
    """The shared batch repeated to 8 samples, and its loss and gradient on one device."""
    big = jax.tree.map(lambda x: jnp.concatenate([x] * 4), batch)
    (loss, _), grads = jax.jit(jax.value_and_grad(model.loss, has_aux=True))(params, big, jax.random.key(5))
    return big, float(loss), grads


def _sharded_loss_and_grads(model, params, big, mesh):
    """The loss and gradient of `big` with params and batch placed on `mesh` (as train.main places them)."""
    from sketcher_jax import sharding

    p_shard = sharding.logical_sharding(model.abstract_params(), mesh)
    b_shard = sharding.batch_sharding(mesh)
    fn = jax.jit(jax.value_and_grad(model.loss, has_aux=True), in_shardings=(p_shard, b_shard, None))
    (loss, _), grads = fn(jax.device_put(params, p_shard), jax.device_put(big, b_shard), jax.random.key(5))
    return p_shard, float(loss), grads


def _assert_same(loss, grads, eight):
    _, loss1, grads1 = eight
    np.testing.assert_allclose(loss, loss1, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(grads1), jax.tree.leaves(grads), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


def test_sharded_loss_equals_single_device(model, params, eight):
    """The loss and its gradient under an fsdp=4 x data=2 mesh of 8 CPU devices match 1 device."""
    from sketcher_jax import sharding

    assert len(jax.devices()) == 8
    p_shard, loss, grads = _sharded_loss_and_grads(
        model, params, eight[0], sharding.make_mesh(data=2, fsdp=4)
    )
    _assert_same(loss, grads, eight)
    assert p_shard["llm"]["layers"]["mlp"]["linear"].spec == P(None, "tensor", "fsdp")
    assert p_shard["llm"]["input_embedding"].spec == P("tensor", "fsdp")


def test_tensor_parallel_loss_equals_single_device(model, params, eight):
    """tensor=2 x fsdp=4 on 8 CPU devices: attention heads, MLP hidden units and the vocabulary are
    split over two devices (and every embed dim over four), and the loss and its gradient match 1
    device. (Not data=2 x fsdp=2 x tensor=2: XLA miscompiles the action head there, see below.)"""
    from sketcher_jax import sharding

    mesh = sharding.make_mesh(data=1, fsdp=4, tensor=2)
    p_shard, loss, grads = _sharded_loss_and_grads(model, params, eight[0], mesh)
    _assert_same(loss, grads, eight)
    layers = p_shard["llm"]["layers"]
    assert layers["mlp"]["linear"].spec == P(None, "tensor", "fsdp")  # [layers, mlp, embed]
    assert layers["attn"]["q_einsum"].spec == P(None, "tensor", "fsdp")  # [layers, heads, embed, head_dim]
    assert p_shard["llm"]["input_embedding"].spec == P("tensor", "fsdp")
    split = [s for s in jax.tree.leaves(p_shard) if "tensor" in jax.tree.leaves(tuple(s.spec))]
    assert len(split) >= 10


@pytest.mark.xfail(
    strict=True, raises=AssertionError, reason="XLA CPU SPMD miscompile on a 2x2x2 mesh (jaxlib 0.10.2)"
)
def test_xla_concat_then_two_tensor_sharded_matmuls_on_a_2x2x2_mesh():
    """The pattern of the action head's time MLP (`ActionSketcher.embed_suffix`: concat([actions, time
    embedding]) -> action_time_mlp_in -> action_time_mlp_out, both kernels P("tensor", "fsdp")) with the
    batch over data=2 x fsdp=2 and tensor=2 comes out wrong (relative error ~1, so the model's action
    loss and gradients differ from 1 device on that mesh); fsdp=4 x tensor=2 and data=4 x tensor=2 are
    right. Strict: passes (and so fails) once XLA is fixed."""
    from jax.sharding import NamedSharding

    mesh = jax.make_mesh((2, 2, 2), ("data", "fsdp", "tensor"), axis_types=(jax.sharding.AxisType.Auto,) * 3)
    rng = np.random.default_rng(0)
    a, b, w1, w2 = (rng.normal(size=s).astype(np.float32) for s in ((32, 32), (32, 32), (64, 32), (32, 32)))

    def f(a, b, w1, w2):
        return (jnp.concatenate([a, b], -1) @ w1) @ w2

    batch, weight = NamedSharding(mesh, P(("data", "fsdp"))), NamedSharding(mesh, P("tensor", "fsdp"))
    out = jax.jit(f, in_shardings=(batch, batch, weight, weight))(a, b, w1, w2)
    _close(out, jax.jit(f)(a, b, w1, w2))


def test_generate_matches_stepwise_greedy_and_stops_per_example(model, params, batch):
    """`generate` (lax.while_loop) == a Python loop of decode_step; each example stops at its <EOR>."""
    cache, _ = model.prefill(params, prefix_obs(batch.obs, PREFIX), 8)
    first = jnp.array([10, 20], jnp.int32)  # distinct inputs -> distinct greedy continuations
    logits, cache = model.decode_step(params, cache, first)
    expected, c, lg = [], cache, logits
    for _ in range(4):
        tok = jnp.argmax(lg, -1).astype(jnp.int32)
        expected.append(np.asarray(tok))
        lg, c = model.decode_step(params, c, tok)
    expected = np.stack(expected, 1)
    out, lengths, _ = model.generate(params, cache, logits, jax.random.key(0), max_len=4)
    np.testing.assert_array_equal(np.asarray(out), expected)
    # Declare sample 0's first greedy token to be <EOR>: it stops there, sample 1 runs on.
    eor = int(expected[0, 0])
    assert eor not in expected[1].tolist(), expected
    stopper = type(model)(model.config.replace(eor_id=eor))
    out, lengths, _ = stopper.generate(params, cache, logits, jax.random.key(0), max_len=4)
    assert np.asarray(lengths).tolist() == [1, 4]
    pad = model.config.pad_id
    np.testing.assert_array_equal(np.asarray(out)[0], [eor, pad, pad, pad])
    np.testing.assert_array_equal(np.asarray(out)[1], expected[1])
    sampled, _, _ = model.generate(params, cache, logits, jax.random.key(1), max_len=4, temperature=1.0)
    assert sampled.shape == (2, 4)
