"""The jitted training step: sketch augmentation + sketch rendering + model loss + optimiser update.

Everything runs on the accelerator inside one `jax.jit`: the host only fetches the next batch.
A *raw batch* is what the data pipeline yields (`sketcher_jax.data.samples`: images with the
keyframe reference view in slot 2, the subtask's sketch as `sketch/<field>` arrays, tokens,
action targets); `augmented_batch` perturbs the sketch (stage-3 augmentation) and hands it to
`samples.model_batch`, which renders it onto the reference view with `sketch.render`, the same
path the agent uses at inference.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from sketcher_jax import sketch
from sketcher_jax.data import samples
from sketcher_jax.models import Batch, LossWeights, SketcherModel


@flax.struct.dataclass
class TrainState:
    """step i32[]; params and opt_state pytrees; ema_params (None when EMA is off)."""

    step: jax.Array
    params: Any
    opt_state: Any
    ema_params: Any = None


@dataclasses.dataclass(frozen=True)
class StepConfig:
    """Static settings of the step (hashable, so the step can close over them)."""

    perturb: bool = True
    min_iou: float = 0.8
    point_radius: float = 5.0
    loss: LossWeights = LossWeights()
    ema_decay: float = 0.0


def augmented_batch(raw: dict, rng: jax.Array, cfg: StepConfig) -> Batch:
    """The model's `Batch` from a raw batch, with the stage-3 sketch perturbation when enabled."""
    arrays = samples.sketch_arrays(raw)
    if cfg.perturb:
        keys = jax.random.split(rng, raw["tokens"].shape[0])
        arrays = jax.vmap(
            lambda k, a: sketch.perturb(k, a, min_iou=cfg.min_iou, point_radius=cfg.point_radius)
        )(keys, arrays)
    return samples.model_batch(raw, sketch=arrays)


def make_train_step(model: SketcherModel, tx: optax.GradientTransformation, cfg: StepConfig):
    """`step(state, raw_batch, rng) -> (state, metrics)`, pure; jit it with shardings + donation."""

    def step(state: TrainState, raw: dict, rng: jax.Array):
        k_aug, k_loss = jax.random.split(jax.random.fold_in(rng, state.step))
        batch = augmented_batch(raw, k_aug, cfg)
        (_, metrics), grads = jax.value_and_grad(model.loss, has_aux=True)(
            state.params, batch, k_loss, cfg.loss
        )
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema = state.ema_params
        if ema is not None:
            ema = optax.incremental_update(params, ema, 1.0 - cfg.ema_decay)
        metrics = dict(metrics, grad_norm=optax.tree.norm(grads), update_norm=optax.tree.norm(updates))
        return TrainState(step=state.step + 1, params=params, opt_state=opt_state, ema_params=ema), metrics

    return step


def init_state(
    model: SketcherModel, tx: optax.GradientTransformation, rng: jax.Array, ema: bool
) -> TrainState:
    params = model.init(rng)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=tx.init(params),
        ema_params=jax.tree.map(jnp.copy, params) if ema else None,
    )
