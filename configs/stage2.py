"""Stage 2: reasoning-to-sketch samples only; LR ViT 1e-6 / LLM 5e-5, cosine, 3 % warmup, batch 32,
length 8192, accumulation 2. The action expert is not trained (frozen: no reasoning sample uses it)."""

from configs.base import get_base_config, reasoning_only


def get_config(variant: str = "pi0"):
    c = reasoning_only(get_base_config(variant or "pi0"), vision_lr=1e-6, llm_lr=5e-5)
    c.stage = 2
    if c.variant == "pi0":
        c.data.max_len = 8192
    return c
