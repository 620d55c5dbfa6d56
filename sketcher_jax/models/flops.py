"""Model FLOP counts for MFU: 6 x matmul parameters x tokens (forward + backward), plus attention.

Counts *model* FLOPs: every matmul that touches a token (vision tower on image patches, each
Gemma stream on its own tokens, tied logits on the text positions) and the attention score and
value products over the whole sequence (x 3 for forward + backward). Recomputation under remat is
not counted, as is usual for MFU.
"""

from __future__ import annotations

from sketcher_jax.models.config import ModelConfig


def _stream_matmul_params(c) -> int:
    """Per-token matmul parameters of one Gemma stream (attention + MLP, all layers)."""
    attn = c.width * c.head_dim * (2 * c.num_heads + 2 * c.num_kv_heads)
    mlp = 3 * c.width * c.mlp_dim
    return c.depth * (attn + mlp)


def train_flops_per_sample(cfg: ModelConfig, text_len: int) -> float:
    """Model FLOPs of forward + backward for one sample (see module docstring)."""
    v = cfg.vision
    patches = v.num_patches
    vit = v.depth * (4 * v.width**2 + 2 * v.width * v.mlp_dim) + 3 * v.patch_size**2 * v.width
    vit += v.width * cfg.backbone.width  # projection head
    vision = 6 * vit * patches * cfg.num_images + 3 * 4 * v.depth * patches**2 * v.width * cfg.num_images
    t0 = cfg.image_tokens + text_len
    t1 = 1 + cfg.action_horizon
    llm = 6 * (_stream_matmul_params(cfg.backbone) * t0 + _stream_matmul_params(cfg.expert) * t1)
    total = t0 + t1
    attention = 3 * 4 * cfg.backbone.depth * total**2 * cfg.backbone.num_heads * cfg.backbone.head_dim
    logits = 6 * text_len * cfg.vocab_size * cfg.backbone.width
    return float(vision + llm + attention + logits)
