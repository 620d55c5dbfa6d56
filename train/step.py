"""The jitted training step: sketch augmentation + sketch rendering + model loss + optimiser update.

Everything runs on the accelerator inside one `jax.jit`: the host only fetches the next batch.
A *raw batch* is what the data pipeline yields (`sketcher_jax.data.samples`: images with the
keyframe reference view in slot 2, the subtask's sketch as `sketch/<field>` arrays, tokens,
action targets); `augmented_batch` perturbs the sketch (stage-3 augmentation) and hands it to
`model_inputs.model_batch`, which renders it onto the reference view with `sketch.render`, the same
path the agent uses at inference.

Only the trained parameter groups are differentiated: the loss is taken as a function of them with
the frozen groups closed over, so no backward pass runs through a frozen tower (stage 3's vision
tower), and the gradient norms (clipping and the logged `grad_norm`, `grad_norm/<group>`) cover only
what is trained. Under gradient accumulation (`optax.MultiSteps`) the EMA advances once per applied
optimiser update, not once per micro-step. When every micro-batch comes as `mode_parts` one-mode parts
(`data.action_text_len`: a reasoning and an action batch), each part's loss counts in full: MultiSteps
averages the parts' gradients, so the step scales each by `mode_parts` and an update follows the sum of the
two modes' losses, as a mixed batch would (text CE + flow MSE).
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
from sketcher_jax.model_inputs import model_batch
from sketcher_jax.models import Batch, LossWeights, SketcherModel
from sketcher_jax.models.sketcher import PARAM_GROUPS, param_groups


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
    frozen: tuple[str, ...] = ()  # parameter groups not trained (the optimiser's `optimizer.frozen`)
    # The (perturbed) sketch's grasp point and goal also in the state (data.sketch_state).
    sketch_in_state: bool = False
    # One-mode parts per micro-batch (2 with data.action_text_len): each part's loss counts whole.
    mode_parts: int = 1

    def __post_init__(self):
        unknown = set(self.frozen) - set(PARAM_GROUPS)
        if unknown:
            raise ValueError(
                f"StepConfig.frozen has unknown groups {sorted(unknown)}; groups: {PARAM_GROUPS}"
            )
        if set(self.frozen) >= set(PARAM_GROUPS):
            raise ValueError(f"StepConfig.frozen={self.frozen} freezes every group: nothing to train")
        if self.mode_parts < 1:
            raise ValueError(f"StepConfig.mode_parts must be >= 1, got {self.mode_parts}")


def augmented_batch(raw: dict, rng: jax.Array, cfg: StepConfig) -> Batch:
    """The model's `Batch` from a raw batch, with the stage-3 sketch perturbation when enabled."""
    arrays = samples.sketch_arrays(raw)
    if cfg.perturb:
        keys = jax.random.split(rng, raw["tokens"].shape[0])
        arrays = jax.vmap(
            lambda k, a: sketch.perturb(k, a, min_iou=cfg.min_iou, point_radius=cfg.point_radius)
        )(keys, arrays)
    return model_batch(raw, sketch=arrays, sketch_in_state=cfg.sketch_in_state)


def make_train_step(model: SketcherModel, tx: optax.GradientTransformation, cfg: StepConfig):
    """`step(state, raw_batch, rng) -> (state, metrics)`, pure; jit it with shardings + donation.

    `tx` must freeze the groups `cfg.frozen` names (`train.optimizer.make_optimizer` does, from the
    same config): their gradient is not computed and reaches `tx` as zeros."""
    trained_groups = tuple(g for g in PARAM_GROUPS if g not in cfg.frozen)

    def step(state: TrainState, raw: dict, rng: jax.Array):
        k_aug, k_loss = jax.random.split(jax.random.fold_in(rng, state.step))
        batch = augmented_batch(raw, k_aug, cfg)
        leaves, treedef = jax.tree.flatten(state.params)
        labels = jax.tree.leaves(param_groups(state.params))
        trained = {g: [x for x, label in zip(leaves, labels) if label == g] for g in trained_groups}

        def assemble(parts: dict[str, list], fill) -> Any:
            """The params tree with `parts[group]` where trained and `fill(param)` where frozen."""
            its = {g: iter(v) for g, v in parts.items()}
            return treedef.unflatten(
                [next(its[label]) if label in its else fill(x) for x, label in zip(leaves, labels)]
            )

        def loss_of_trained(parts):
            loss, metrics = model.loss(assemble(parts, lambda x: x), batch, k_loss, cfg.loss)
            return loss * cfg.mode_parts, metrics

        (_, metrics), grads = jax.value_and_grad(loss_of_trained, has_aux=True)(trained)
        updates, opt_state = tx.update(assemble(grads, jnp.zeros_like), state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema = state.ema_params
        if ema is not None:
            rate = 1.0 - cfg.ema_decay
            if isinstance(opt_state, optax.MultiStepsState):  # accumulating: only applied updates count
                rate = jnp.where(opt_state.gradient_step > state.opt_state.gradient_step, rate, 0.0)
            ema = optax.incremental_update(params, ema, rate)
        metrics = dict(
            metrics,
            grad_norm=optax.tree.norm(grads),
            update_norm=optax.tree.norm(updates),
            **{f"grad_norm/{g}": optax.tree.norm(v) for g, v in grads.items()},
        )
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
