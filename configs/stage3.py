"""Stage 3: the mode-balanced mix of reasoning and action samples; ViT frozen, LLM 1e-5, expert 1e-4,
constant LR with 5 % warmup, batch 32, 20 epochs, accumulation 2 (the paper's recipe)."""

from configs.base import get_base_config


def get_config(variant: str = "pi0"):
    c = get_base_config(variant or "pi0")
    c.stage = 3
    c.num_epochs = 20 if c.variant == "pi0" else 0
    return c
