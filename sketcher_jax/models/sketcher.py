"""The Action-Sketcher network: SigLIP images + Gemma backbone + Gemma action expert (pi0 layout).

Sequence (fixed length): [image tokens][text tokens][state token][H action tokens].
Images and text go through the backbone stream, state and actions through the expert
stream; both share attention. Attention follows the prefix-LM rule over the whole
sequence: token i sees key j iff j is valid and cumsum(ar)[j] <= cumsum(ar)[i], where ar is
False on images and the text prefix, True on every generated text token, True on the
state token and on the first action token (actions form one block). RoPE positions are
cumsum(valid) - 1, so padding in the middle does not shift later tokens.

This module holds the `nn.Module`; `sketcher_jax.models.model.SketcherModel` wraps it in
pure functions (loss, prefill, decode, action sampling).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from sketcher_jax.models import siglip
from sketcher_jax.models.common import Array
from sketcher_jax.models.config import ModelConfig
from sketcher_jax.models.gemma import MixtureOfTransformers


def prefix_lm_mask(key_mask: Array, ar_mask: Array, query_ar: Array | None = None) -> Array:
    """bool[B, T, S] from key validity bool[B, S] and ar bool[B, S] (queries = keys when
    `query_ar` is None, else queries are the last T tokens with ar `query_ar` bool[B, T])."""
    cum = jnp.cumsum(ar_mask.astype(jnp.int32), axis=-1)
    q_cum = cum if query_ar is None else cum[:, -query_ar.shape[1] :]
    return key_mask[:, None, :] & (cum[:, None, :] <= q_cum[:, :, None])


def posemb_sincos(t: Array, width: int, min_period: float = 4e-3, max_period: float = 4.0) -> Array:
    """Sinusoidal embedding of flow time t f32[B] -> f32[B, width] (periods spread geometrically).

    The angular frequency is evaluated as ((1 / period) * 2) * pi in float32, the rounding openpi uses,
    not 2 pi / period: the two differ by one ulp for some periods, which at the shortest period (angles
    up to ~1570 rad) moves sin / cos by ~1e-4, so imported weights would see a different embedding."""
    if width % 2:
        raise ValueError(f"time embedding width must be even, got {width}")
    frac = jnp.linspace(0.0, 1.0, width // 2)
    period = min_period * (max_period / min_period) ** frac
    freq = 1.0 / period * 2 * jnp.pi  # left to right: (1 / period) * 2, then * pi
    angle = t[:, None].astype(jnp.float32) * freq[None, :]
    return jnp.concatenate([jnp.sin(angle), jnp.cos(angle)], axis=-1)


def _dense(features: int, axes: tuple, dtype, param_dtype, name: str) -> nn.Dense:
    return nn.Dense(
        features,
        dtype=dtype,
        param_dtype=param_dtype,
        kernel_init=nn.with_logical_partitioning(nn.initializers.lecun_normal(), axes),
        bias_init=nn.with_logical_partitioning(nn.initializers.zeros, axes[-1:]),
        name=name,
    )


class ActionSketcher(nn.Module):
    """Parameters: `img` (vision), `llm` (MoT trunk + embedder), and the action head
    `state_proj`, `action_in_proj`, `action_time_mlp_in`, `action_time_mlp_out`, `action_out_proj`."""

    config: ModelConfig

    def setup(self):
        c = self.config
        dt, pdt = c.compute_dtype, c.weights_dtype
        self.img = siglip.VisionEncoder(
            c.vision, out_width=c.backbone.width, dtype=dt, param_dtype=pdt, remat_policy=c.remat, scan=c.scan
        )
        self.llm = MixtureOfTransformers(
            (c.backbone, c.expert),
            c.vocab_size,
            dtype=dt,
            param_dtype=pdt,
            remat=c.remat,
            scan=c.scan,
            implementation=c.attention,
            insulate=c.knowledge_insulation,
        )
        # The action head is small and computes in fp32 (as openpi), whatever the trunk's dtype.
        w, f32 = c.expert.width, jnp.float32
        self.state_proj = _dense(w, ("action", "embed"), f32, pdt, "state_proj")
        self.action_in_proj = _dense(w, ("action", "embed"), f32, pdt, "action_in_proj")
        self.action_time_mlp_in = _dense(w, ("mlp", "embed"), f32, pdt, "action_time_mlp_in")
        self.action_time_mlp_out = _dense(w, ("mlp", "embed"), f32, pdt, "action_time_mlp_out")
        self.action_out_proj = _dense(c.action_dim, ("embed", "action"), f32, pdt, "action_out_proj")

    # -- embeddings ------------------------------------------------------------------------------

    def embed_prefix(self, images: Array, image_mask: Array, tokens: Array, text_mask: Array, text_ar: Array):
        """images f32[B, N, H, W, 3] in [-1, 1], image_mask bool[B, N], tokens i32[B, L], text masks
        bool[B, L] -> (embeddings [B, N*P + L, D], valid bool[B, N*P + L], ar bool[B, N*P + L])."""
        img = self.img(images)  # [B, N*P, D]
        per_image = img.shape[1] // images.shape[1]
        img_valid = jnp.repeat(image_mask, per_image, axis=1)
        txt = self.llm.embed(tokens)
        emb = jnp.concatenate([img.astype(txt.dtype), txt], axis=1)
        valid = jnp.concatenate([img_valid, text_mask], axis=1)
        ar = jnp.concatenate([jnp.zeros_like(img_valid), text_ar], axis=1)
        return emb, valid, ar

    def embed_suffix(self, state: Array, x_t: Array, t: Array):
        """state f32[B, A], noisy actions f32[B, H, A], time f32[B] -> ([B, 1+H, D_e], ar bool[1+H])."""
        c = self.config
        state_tok = self.state_proj(state)[:, None]
        act = self.action_in_proj(x_t)
        temb = jnp.broadcast_to(posemb_sincos(t, c.expert.width)[:, None], act.shape).astype(act.dtype)
        h = self.action_time_mlp_out(nn.swish(self.action_time_mlp_in(jnp.concatenate([act, temb], -1))))
        emb = jnp.concatenate([state_tok.astype(h.dtype), h], axis=1)
        ar = jnp.zeros((1 + c.action_horizon,), bool).at[:2].set(True)
        return emb, ar

    # -- trunk -------------------------------------------------------------------------------------

    def trunk(self, xs, positions, mask, cache=None, write_index=None):
        return self.llm(xs, positions, mask, cache, write_index)

    def logits(self, x: Array) -> Array:
        return self.llm.logits(x)

    def velocity(self, action_out: Array) -> Array:
        """Expert outputs at the action tokens [B, H, D_e] -> velocity f32[B, H, A]."""
        return self.action_out_proj(action_out).astype(jnp.float32)

    def __call__(self, images, image_mask, tokens, text_mask, text_ar, state, x_t, t):
        """Full forward (training and init): (text hidden [B, L, D], velocity f32[B, H, A])."""
        prefix, valid, ar = self.embed_prefix(images, image_mask, tokens, text_mask, text_ar)
        suffix, suffix_ar = self.embed_suffix(state, x_t, t)
        B = tokens.shape[0]
        valid = jnp.concatenate([valid, jnp.ones((B, suffix.shape[1]), bool)], axis=1)
        ar = jnp.concatenate([ar, jnp.broadcast_to(suffix_ar, (B, suffix.shape[1]))], axis=1)
        positions = jnp.cumsum(valid, axis=1) - 1
        (prefix_out, suffix_out), _ = self.trunk([prefix, suffix], positions, prefix_lm_mask(valid, ar))
        text_out = prefix_out[:, -tokens.shape[1] :]
        return text_out, self.velocity(suffix_out[:, 1:])


PARAM_GROUPS = ("vision", "llm", "expert")


def param_group(path: tuple[str, ...]) -> str:
    """The part a parameter belongs to, from its path in the params tree: "vision" (`img`),
    "expert" (stream-1 weights of `llm`, suffixed `_1`, and the action head) or "llm" (the rest)."""
    if path[0] == "img":
        return "vision"
    if path[0] != "llm":
        return "expert"  # state_proj, action_in_proj, action_time_mlp_*, action_out_proj
    return "expert" if any(p.endswith("_1") and not p.startswith("layers_") for p in path) else "llm"


def param_groups(params) -> dict:
    """A tree like `params` whose leaves are the group names (for optax.multi_transform)."""
    return jax.tree_util.tree_map_with_path(
        lambda kp, _: param_group(tuple(str(getattr(k, "key", k)) for k in kp)), params
    )
