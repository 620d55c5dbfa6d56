"""Stage 1: grounding / pointing / spatial QA / temporal planning; ViT + LLM trainable, LR 1e-6 / 1e-4,
cosine, 3 % warmup, global batch 256, length 4096, accumulation 4."""

from configs.base import get_base_config, reasoning_only


def get_config(variant: str = "pi0"):
    c = reasoning_only(get_base_config(variant or "pi0"), vision_lr=1e-6, llm_lr=1e-4)
    c.stage = 1
    if c.variant == "pi0":
        c.batch_size, c.grad_accumulation, c.data.max_len = 256, 4, 4096
    return c
