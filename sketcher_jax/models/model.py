"""Pure functions over the Action-Sketcher network: init, loss, prefill, decode, action sampling.

`SketcherModel(config)` holds no state; every method is a pure function of
(params, inputs, rng) and can be jitted (the model object is hashable and static).

Inference protocol (the See-Think-Sketch-Act step):
  1. `prefill(params, obs)` over images + prefix text -> `KVCache` and gate logits over
     (<BOR>, <BOA>) from the last valid prefix token.
  2. `decode_step(params, cache, gate)` appends the chosen gate token.
  3. `<BOR>`: `generate(...)` decodes the reasoning until <EOR> (per example) or a maximum.
     `<BOA>`: `sample_actions(params, cache, state, rng)` integrates the flow with the cache.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from sketcher_jax import flow, losses
from sketcher_jax.models.common import Array
from sketcher_jax.models.config import ModelConfig
from sketcher_jax.models.quantize import take_rows
from sketcher_jax.models.sketcher import ActionSketcher, prefix_lm_mask


def keys_per_row(rng: Array) -> bool:
    """Whether `rng` is one typed key per row (key[B]) rather than one key (typed, or raw u32[2])."""
    return jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key) and rng.ndim == 1


@flax.struct.dataclass
class Observation:
    """Model inputs of one step. images f32[B, N, H, W, 3] in [-1, 1] (cameras + sketch image),
    image_mask bool[B, N], tokens i32[B, L], input_mask / ar_mask bool[B, L], state f32[B, A]."""

    images: Array
    image_mask: Array
    tokens: Array
    input_mask: Array
    ar_mask: Array
    state: Array


@flax.struct.dataclass
class Batch:
    """A training batch: `obs` plus targets. loss_mask bool[B, L] marks the text targets (gate +
    reasoning); actions f32[B, H, A]; action_mask bool[B, H, A] marks valid steps x valid dims of
    action samples (all False for reasoning samples)."""

    obs: Observation
    loss_mask: Array
    actions: Array
    action_mask: Array


@flax.struct.dataclass
class KVCache:
    """Fixed-size KV buffer. k, v [layers, B, S, K, H]; key_mask bool[B, S] (filled, valid slots;
    every token after the prefix sees all of them); position i32[B] (RoPE position of the next token);
    index i32[] (next slot to write); last_hidden [B, D] (backbone output of the last token)."""

    k: Array
    v: Array
    key_mask: Array
    position: Array
    index: Array
    last_hidden: Array


@dataclasses.dataclass(frozen=True)
class LossWeights:
    text: float = 1.0
    action: float = 1.0


@dataclasses.dataclass(frozen=True, eq=True)
class SketcherModel:
    config: ModelConfig

    @functools.cached_property
    def module(self) -> ActionSketcher:
        return ActionSketcher(self.config)

    # -- construction ------------------------------------------------------------------------------

    def dummy_batch(self, batch: int, text_len: int) -> Batch:
        c = self.config
        size = c.vision.image_size
        obs = Observation(
            images=jnp.zeros((batch, c.num_images, size, size, 3), jnp.float32),
            image_mask=jnp.ones((batch, c.num_images), bool),
            tokens=jnp.zeros((batch, text_len), jnp.int32),
            input_mask=jnp.ones((batch, text_len), bool),
            ar_mask=jnp.zeros((batch, text_len), bool),
            state=jnp.zeros((batch, c.action_dim), jnp.float32),
        )
        return Batch(
            obs=obs,
            loss_mask=jnp.zeros((batch, text_len), bool),
            actions=jnp.zeros((batch, c.action_horizon, c.action_dim), jnp.float32),
            action_mask=jnp.zeros((batch, c.action_horizon, c.action_dim), bool),
        )

    def init_boxed(self, rng: Array, text_len: int = 8):
        """Parameters with their logical-axis metadata (nn.Partitioned leaves)."""
        b = self.dummy_batch(1, text_len)
        o = b.obs
        t = jnp.ones((1,), jnp.float32)
        return self.module.init(
            rng, o.images, o.image_mask, o.tokens, o.input_mask, o.ar_mask, o.state, b.actions, t
        )["params"]

    def init(self, rng: Array, text_len: int = 8):
        """Plain parameter pytree."""
        return nn.unbox(self.init_boxed(rng, text_len))

    def abstract_params(self):
        """ShapeDtypeStructs of the boxed parameters, without allocating them."""
        return jax.eval_shape(self.init_boxed, jax.random.key(0))

    def _apply(self, params, *args, method=None):
        return self.module.apply({"params": params}, *args, method=method)

    # -- training --------------------------------------------------------------------------------

    def forward(self, params, obs: Observation, x_t: Array, t: Array):
        """(text hidden [B, L, D], velocity f32[B, H, A]) of the full sequence."""
        return self._apply(
            params, obs.images, obs.image_mask, obs.tokens, obs.input_mask, obs.ar_mask, obs.state, x_t, t
        )

    def loss(self, params, batch: Batch, rng: Array, weights: LossWeights = LossWeights()):
        """(loss, metrics) with text CE on gate + reasoning tokens and flow MSE on actions."""
        obs = batch.obs
        B = obs.tokens.shape[0]
        k_noise, k_time = jax.random.split(rng)
        noise = jax.random.normal(k_noise, batch.actions.shape, jnp.float32)
        t = flow.sample_time(k_time, B)
        x_t, u = flow.noisy_actions(noise, batch.actions, t)
        hidden, v = self.forward(params, obs, x_t, t)

        targets, w = losses.shifted_targets(obs.tokens, batch.loss_mask)
        embedding = params["llm"]["input_embedding"]
        ce_sum, correct, pred = losses.chunked_cross_entropy(hidden, embedding, targets, w)
        n_text = w.sum()
        text_loss = ce_sum / jnp.maximum(n_text, 1.0)
        action_loss, n_action = losses.flow_matching_loss(v, u, batch.action_mask)

        # The gate is the first text target of every sample (predicted at the position before it).
        gate_pos = jnp.argmax(w > 0, axis=1)
        has_gate = w.sum(axis=1) > 0
        gate_target = jnp.take_along_axis(targets, gate_pos[:, None], 1)[:, 0]
        gate_hidden = jnp.take_along_axis(hidden, gate_pos[:, None, None], 1)[:, 0]
        gate_pred = self._gate_choice(self._gate_logits(embedding, gate_hidden))
        gate_acc = jnp.sum((gate_pred == gate_target) * has_gate) / jnp.maximum(has_gate.sum(), 1)

        total = weights.text * text_loss + weights.action * action_loss
        metrics = {
            "loss": total,
            "text_loss": text_loss,
            "action_loss": action_loss,
            "token_accuracy": correct / jnp.maximum(n_text, 1.0),
            "gate_accuracy": gate_acc,
            "text_tokens": n_text,
            "action_elements": n_action,
        }
        del pred
        return total, metrics

    # -- inference -------------------------------------------------------------------------------

    def _gate_logits(self, embedding: Array, hidden: Array) -> Array:
        """Logits over (<BOR>, <BOA>) only: f32[B, 2]."""
        ids = jnp.array([self.config.bor_id, self.config.boa_id])
        return jnp.einsum("BD,GD->BG", hidden.astype(jnp.float32), take_rows(embedding, ids))

    def _gate_choice(self, gate_logits: Array) -> Array:
        ids = jnp.array([self.config.bor_id, self.config.boa_id])
        return ids[jnp.argmax(gate_logits, axis=-1)]

    def prefill(self, params, obs: Observation, max_decode_len: int) -> tuple[KVCache, Array]:
        """Runs images + prefix text through the backbone; returns the cache (with room for
        `max_decode_len` more tokens) and gate logits f32[B, 2] over (<BOR>, <BOA>).
        `obs.tokens` holds only the prefix (right-padded; no gate token)."""

        def run(module):
            emb, valid, ar = module.embed_prefix(
                obs.images, obs.image_mask, obs.tokens, obs.input_mask, obs.ar_mask
            )
            positions = jnp.cumsum(valid, axis=1) - 1
            (out, _), kv = module.trunk([emb, None], positions, prefix_lm_mask(valid, ar))
            return out, valid, kv

        out, valid, (k, v) = nn.apply(run, self.module)({"params": params})
        B, S = valid.shape
        last = jnp.sum(valid, axis=1) - 1  # prefix rows are bidirectional, so any valid row works
        last_idx = S - 1 - jnp.argmax(valid[:, ::-1], axis=1)
        last_hidden = jnp.take_along_axis(out, last_idx[:, None, None], 1)[:, 0]
        pad = [(0, 0), (0, 0), (0, max_decode_len), (0, 0), (0, 0)]
        cache = KVCache(
            k=jnp.pad(k, pad),
            v=jnp.pad(v, pad),
            key_mask=jnp.pad(valid, ((0, 0), (0, max_decode_len))),
            position=last + 1,
            index=jnp.asarray(S, jnp.int32),
            last_hidden=last_hidden,
        )
        return cache, self._gate_logits(params["llm"]["input_embedding"], last_hidden)

    def decode_step(self, params, cache: KVCache, tokens: Array) -> tuple[Array, KVCache]:
        """Appends generated tokens i32[B] (causal: each is a new attention block) and returns the
        next-token logits f32[B, V] and the updated cache."""
        key_mask = jax.lax.dynamic_update_slice_in_dim(
            cache.key_mask, jnp.ones((tokens.shape[0], 1), bool), cache.index, axis=1
        )

        def run(module):
            emb = module.llm.embed(tokens[:, None])
            mask = key_mask[:, None, :]  # all filled slots precede the new token
            (out, _), kv = module.trunk(
                [emb, None], cache.position[:, None], mask, (cache.k, cache.v), cache.index
            )
            return out[:, 0], kv, module.logits(out)[:, 0]

        hidden, (k, v), logits = nn.apply(run, self.module)({"params": params})
        new = cache.replace(
            k=k,
            v=v,
            key_mask=key_mask,
            position=cache.position + 1,
            index=cache.index + 1,
            last_hidden=hidden,
        )
        return logits, new

    def generate(
        self,
        params,
        cache: KVCache,
        logits: Array,
        rng: Array,
        *,
        max_len: int,
        temperature: float | Array = 0.0,
        active: Array | None = None,
    ) -> tuple[Array, Array, KVCache]:
        """Decodes up to `max_len` tokens after <BOR> inside `lax.while_loop`, stopping each example
        at <EOR>. `logits` f32[B, V] are those returned by `decode_step` for the gate. `temperature`
        (a Python float or a traced f32[] / f32[B]; 0 = greedy) may change without recompiling;
        rows where `active` bool[B] is False generate nothing (the loop ends when every active row
        stopped). `rng` is one key, or one key per row (`keys_per_row`: row b samples from its own
        stream, whatever the other rows are). Returns tokens i32[B, max_len] (pad after the stop), lengths
        i32[B] (incl. <EOR>), the cache. The cache needs room for max_len more tokens."""
        c = self.config
        B = logits.shape[0]
        per_row = keys_per_row(rng)
        split = jax.vmap(jax.random.split) if per_row else jax.random.split
        categorical = jax.vmap(jax.random.categorical) if per_row else jax.random.categorical

        def pick(key, lg):
            greedy = jnp.argmax(lg, axis=-1).astype(jnp.int32)
            if isinstance(temperature, (int, float)) and temperature == 0.0:
                return greedy
            temp = jnp.broadcast_to(jnp.asarray(temperature, jnp.float32), (B,))
            scaled = lg / jnp.maximum(temp, 1e-6)[:, None]
            sampled = categorical(key, scaled).astype(jnp.int32)
            return jnp.where(temp > 0, sampled, greedy)

        def cond(state):
            step, _, done, *_ = state
            return (step < max_len) & ~jnp.all(done)

        def body(state):
            step, out, done, lengths, lg, cache, key = state
            keys = split(key)  # key[B, 2] per row, else key[2] (or raw u32[2, 2])
            key, sub = (keys[:, 0], keys[:, 1]) if per_row else (keys[0], keys[1])
            tok = jnp.where(done, c.pad_id, pick(sub, lg))
            out = out.at[:, step].set(tok)
            lengths = lengths + (~done)
            done = done | (tok == c.eor_id)
            lg, cache = self.decode_step(params, cache, tok)
            return step + 1, out, done, lengths, lg, cache, key

        init = (
            jnp.int32(0),
            jnp.full((B, max_len), c.pad_id, jnp.int32),
            jnp.zeros((B,), bool) if active is None else ~active,
            jnp.zeros((B,), jnp.int32),
            logits,
            cache,
            rng,
        )
        _, out, _, lengths, _, cache, _ = jax.lax.while_loop(cond, body, init)
        return out, lengths, cache

    def _suffix_velocity(self, params, state, x_t, t, cache: KVCache):
        """Velocity f32[B, H, A] of the expert over [state, actions] attending to the cache."""

        def run(module):
            emb, ar = module.embed_suffix(state, x_t, t)
            B, T = emb.shape[:2]
            cum = jnp.cumsum(ar)
            within = jnp.broadcast_to(cum[None, :] <= cum[:, None], (B, T, T))  # block rule in the suffix
            to_cache = jnp.broadcast_to(cache.key_mask[:, None, :], (B, T, cache.key_mask.shape[1]))
            mask = jnp.concatenate([to_cache, within], axis=2)
            positions = cache.position[:, None] + jnp.arange(T)[None, :]
            (_, out), _ = module.trunk([None, emb], positions, mask, (cache.k, cache.v), None)
            return module.velocity(out[:, 1:])

        return nn.apply(run, self.module)({"params": params})

    def sample_actions(
        self,
        params,
        cache: KVCache,
        state: Array,
        rng: Array | None = None,
        *,
        noise: Array | None = None,
        num_steps: int = 10,
    ) -> Array:
        """Action chunk f32[B, H, A] by Euler integration from t=1 to 0, reusing the prefix cache
        (which must end with the <BOA> gate). Give `rng` (one key, or one key per row: row b's noise
        then depends on its key alone) or explicit `noise` f32[B, H, A]."""
        c = self.config
        if noise is None:
            if rng is None:
                raise ValueError("sample_actions needs rng or noise")
            shape = (c.action_horizon, c.action_dim)
            if keys_per_row(rng):
                noise = jax.vmap(lambda key: jax.random.normal(key, shape, jnp.float32))(rng)
            else:
                noise = jax.random.normal(rng, (state.shape[0], *shape), jnp.float32)
        return flow.euler_integrate(
            lambda x, t: self._suffix_velocity(params, state, x, t, cache), noise, num_steps
        )

    def sample_actions_uncached(self, params, obs: Observation, noise: Array, num_steps: int = 10) -> Array:
        """Reference: the same integration recomputing the whole sequence (obs text ends with <BOA>)."""
        return flow.euler_integrate(lambda x, t: self.forward(params, obs, x, t)[1], noise, num_steps)
