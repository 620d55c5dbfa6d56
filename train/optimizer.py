"""The paper's optimiser recipe with optax: AdamW with one learning rate per part of the model.

Parts ("vision", "llm", "expert"; see `sketcher_jax.models.sketcher.param_group`) each get their
own schedule through `optax.multi_transform`; frozen parts get `optax.set_to_zero()`, which has
no state, so they carry no Adam moments. Global-norm clipping comes first and measures the trained
groups only (a frozen group's gradient, were it passed in, must not shrink the others' updates);
gradient accumulation wraps everything in `optax.MultiSteps` over `micro_steps(cfg)` micro-steps.
"""

from __future__ import annotations

import jax
import ml_collections
import optax

from sketcher_jax.models.sketcher import PARAM_GROUPS, param_groups


def make_schedule(peak: float, total_steps: int, warmup_fraction: float, kind: str) -> optax.Schedule:
    """Linear warmup from 0 over `warmup_fraction` of the steps, then constant or cosine decay to 0."""
    warmup = int(round(warmup_fraction * total_steps))
    if kind == "constant":
        return optax.warmup_constant_schedule(0.0, peak, warmup) if warmup else optax.constant_schedule(peak)
    if kind == "cosine":
        if not warmup:
            return optax.cosine_decay_schedule(peak, max(total_steps, 1))
        return optax.warmup_cosine_decay_schedule(
            0.0, peak, warmup, max(total_steps, warmup + 1), end_value=0.0
        )
    raise ValueError(f"optimizer.schedule must be 'constant' or 'cosine', got {kind!r}")


def mode_parts(cfg: ml_collections.ConfigDict) -> int:
    """One-mode parts per micro-batch: 2 when `data.action_text_len` splits it into a reasoning and an
    action part (stage 3 with reasoning; `data.mode_split`), else 1."""
    return 2 if cfg.stage == 3 and cfg.data.action_text_len > 0 and cfg.data.reasoning else 1


def micro_steps(cfg: ml_collections.ConfigDict) -> int:
    """Micro-steps per optimiser update: `grad_accumulation` x `mode_parts` (one micro-step per part)."""
    return cfg.grad_accumulation * mode_parts(cfg)


def make_optimizer(
    cfg: ml_collections.ConfigDict, total_steps: int
) -> tuple[optax.GradientTransformation, dict[str, optax.Schedule]]:
    """(optimizer over the params tree, the schedule of every trained group) from `cfg.optimizer`.

    `total_steps` counts optimiser updates (after accumulation)."""
    o = cfg.optimizer
    unknown = set(o.frozen) - set(PARAM_GROUPS)
    if unknown:
        raise ValueError(f"optimizer.frozen has unknown groups {sorted(unknown)}; groups: {PARAM_GROUPS}")
    schedules, transforms = {}, {}
    for group in PARAM_GROUPS:
        if group in o.frozen:
            transforms[group] = optax.set_to_zero()
            continue
        lr = float(o.lr[group])
        if lr < 0:
            raise ValueError(f"optimizer.lr.{group} must be >= 0, got {lr}")
        schedules[group] = make_schedule(lr, total_steps, o.warmup_fraction, o.schedule)
        transforms[group] = optax.adamw(schedules[group], b1=o.b1, b2=o.b2, weight_decay=o.weight_decay)
    tx = optax.multi_transform(transforms, param_groups)
    if o.clip_norm > 0:
        frozen = tuple(o.frozen)

        def trained(params):
            return jax.tree.map(lambda group: group not in frozen, param_groups(params))

        tx = optax.chain(optax.masked(optax.clip_by_global_norm(o.clip_norm), trained), tx)
    if micro_steps(cfg) > 1:
        tx = optax.MultiSteps(tx, every_k_schedule=micro_steps(cfg))
    return tx, schedules
