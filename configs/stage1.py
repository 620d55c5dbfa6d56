"""Stage 1: grounding / pointing / spatial QA / temporal planning; ViT + LLM trainable, LR 1e-6 / 1e-4,
cosine, 3 % warmup, global batch 256, length 4096, accumulation 4."""

from configs.base import get_base_config


def get_config(variant: str = "pi0"):
    c = get_base_config(variant or "pi0")
    c.stage = 1
    c.data.mode_balanced = False
    c.optimizer.lr.vision, c.optimizer.lr.llm = 1e-6, 1e-4
    c.optimizer.frozen = ("expert",)
    c.optimizer.schedule = "cosine"
    c.optimizer.warmup_fraction = 0.03
    c.loss.action = 0.0
    c.augment.perturb = False
    if c.variant == "pi0":
        c.batch_size, c.grad_accumulation, c.data.max_len = 256, 4, 4096
    return c
