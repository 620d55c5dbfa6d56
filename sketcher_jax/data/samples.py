"""Training samples from annotated episodes: reasoning samples and action samples.

Reasoning samples are made at every reasoning step of an episode (each subtask start and each scene
change; `Annotation.reasoning_steps`); the target is `format_reasoning(temporal, subtask, spatial,
sketch)` of the subtask being planned, in mode "reasoning". Action samples are made at every step t:
the target is <BOA> followed (in the model) by the chunk actions[t : t + H], zero-padded and masked
past the episode end; the state is state[t].

The prefix of every sample is what the agent knows at that moment, so reasoning and acting see the
same kind of prompt and the gate (<BOR> vs <BOA>) must be read from the images:
  * action sample in subtask k: history = texts of subtasks 0..k-1, current subtask = k, sketch = k's.
  * reasoning sample at the start of subtask k: the agent is still "in" subtask k-1 (history 0..k-2,
    current k-1, sketch k-1; none of these before the first subtask); the target plans subtask k.
  * reasoning sample at a scene change inside subtask k: re-plans k (history 0..k-1, current k,
    sketch k; the target is k's reasoning again).
The sketch image is the base (ego) image at the sketch's subtask keyframe (default its start), onto
which the sketch is rendered in the train step (`model_batch`); before the first reasoning of an
episode there is no sketch: `sketch_valid` False and the sketch image slot masked.

A sample is a flat dict of numpy arrays (S = image size, L = text length, H = horizon, A = action dim):
  images u8[3, S, S, 3] (base at t, wrist at t, sketch reference view); image_mask bool[3];
  sketch/<field> for every `SketchArrays` field (e.g. sketch/boxes f32[max_boxes, 4], coordinates in
  base-image pixels with sketch/image_size = its (width, height)); sketch_valid bool[];
  tokens i32[L]; input_mask, ar_mask, loss_mask bool[L]; state f32[A]; actions f32[H, A];
  action_mask bool[H, A] (valid steps x valid dims, all False for reasoning samples); is_action bool[];
  episode i32[], step i32[].
"""

from __future__ import annotations

import dataclasses
from typing import Any

import cv2
import numpy as np

from sketcher_jax.data.episodes import Episode
from sketcher_jax.data.normalize import Mode, NormStats, normalize
from sketcher_jax.sketch import SketchArrays, SketchSpec, parse, to_arrays
from sketcher_jax.text import SequenceBuilder, format_reasoning

NUM_IMAGES = 3  # base, wrist, sketch image
SKETCH_PREFIX = "sketch/"
SKETCH_FIELDS = tuple(f.name for f in dataclasses.fields(SketchArrays))


@dataclasses.dataclass(frozen=True)
class SampleConfig:
    """How samples are shaped.

    Attributes:
      action_horizon: H, actions per chunk.
      image_size: images are resized to S x S (None keeps the episode's size; base and wrist must match).
      action_dim: state and actions are zero-padded to this many dims (None keeps the dataset's; it must
        not be smaller than either).
      sketch_spec: capacity of the sketch arrays.
      norm_mode: "quantile" or "zscore" (used when norm stats are given).
    """

    action_horizon: int
    image_size: int | None = None
    action_dim: int | None = None
    sketch_spec: SketchSpec = SketchSpec()
    norm_mode: Mode = "quantile"

    def __post_init__(self):
        if self.action_horizon < 1:
            raise ValueError(f"action_horizon must be >= 1, got {self.action_horizon}")


def resize(image: np.ndarray, size: int | None) -> np.ndarray:
    """u8[H, W, 3] -> u8[size, size, 3] (area filter when shrinking, linear when growing)."""
    if size is None or image.shape[:2] == (size, size):
        return image
    shrink = image.shape[0] > size or image.shape[1] > size
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


class SampleBuilder:
    """Builds reasoning and action samples of an `Episode` (see the module docstring)."""

    def __init__(self, sequences: SequenceBuilder, config: SampleConfig, norm_stats: NormStats | None = None):
        self.sequences = sequences
        self.config = config
        self.norm_stats = norm_stats
        self.text_len = sequences.text_len(NUM_IMAGES)

    # -- pieces ------------------------------------------------------------------------------------

    def _pad(self, x: np.ndarray) -> np.ndarray:
        A = self.config.action_dim
        if A is None:
            return x
        if x.shape[-1] > A:
            raise ValueError(f"data has {x.shape[-1]} dims, more than action_dim={A}")
        return np.concatenate([x, np.zeros((*x.shape[:-1], A - x.shape[-1]), x.dtype)], -1)

    def _state(self, ep: Episode, t: int) -> np.ndarray:
        s = ep.state[t]
        if self.norm_stats is not None:
            s = normalize(s, self.norm_stats.state, self.config.norm_mode)
        return self._pad(s.astype(np.float32))

    def _chunk(self, ep: Episode, t: int, is_action: bool) -> tuple[np.ndarray, np.ndarray]:
        H, T, D = self.config.action_horizon, ep.num_steps, ep.action.shape[1]
        a = ep.action[t : t + H]
        if self.norm_stats is not None:
            a = normalize(a, self.norm_stats.action, self.config.norm_mode)
        actions = np.zeros((H, D), np.float32)
        actions[: len(a)] = a
        valid = np.zeros((H, D), bool)
        if is_action:
            valid[: min(H, T - t)] = True
        else:
            actions[:] = 0.0
        return self._pad(actions), self._pad(valid)

    def _sketch(self, ep: Episode, k: int) -> tuple[dict[str, np.ndarray], np.ndarray, bool]:
        """(sketch arrays, reference view u8[S, S, 3], valid) of subtask k (k < 0: none)."""
        H, W = ep.base_rgb.shape[1:3]
        cfg = self.config
        if k < 0:
            arrays = to_arrays(parse("{}"), cfg.sketch_spec, width=W, height=H)
            ref = np.zeros_like(resize(ep.base_rgb[0], cfg.image_size))
            valid = False
        else:
            sub = ep.annotation.subtasks[k]
            arrays = to_arrays(parse(sub.sketch), cfg.sketch_spec, width=W, height=H)
            ref = resize(ep.base_rgb[sub.keyframe_step], cfg.image_size)
            valid = True
        fields = {SKETCH_PREFIX + f: np.asarray(getattr(arrays, f)) for f in SKETCH_FIELDS}
        return fields, ref, valid

    def _images(self, ep: Episode, t: int, ref: np.ndarray) -> np.ndarray:
        size = self.config.image_size
        base, wrist = resize(ep.base_rgb[t], size), resize(ep.wrist_rgb[t], size)
        if base.shape != wrist.shape:
            raise ValueError(f"base {base.shape} and wrist {wrist.shape} images differ: set image_size")
        return np.stack([base, wrist, ref])

    # -- samples -----------------------------------------------------------------------------------

    def _sample(self, ep, t, *, is_action, sketch_k, history, subtask, target, episode_index) -> dict:
        fields, ref, valid = self._sketch(ep, sketch_k)
        seq = self.sequences.build(
            num_images=NUM_IMAGES,
            instruction=ep.language_instruction,
            history=history,
            subtask=subtask,
            mode="action" if is_action else "reasoning",
            target=target,
        )
        actions, action_mask = self._chunk(ep, t, is_action)
        return {
            "images": self._images(ep, t, ref),
            "image_mask": np.array([True, True, valid]),
            **fields,
            "sketch_valid": np.asarray(valid),
            "tokens": seq.tokens,
            "input_mask": seq.input_mask,
            "ar_mask": seq.ar_mask,
            "loss_mask": seq.loss_mask,
            "state": self._state(ep, t),
            "actions": actions,
            "action_mask": action_mask,
            "is_action": np.asarray(is_action),
            "episode": np.asarray(episode_index, np.int32),
            "step": np.asarray(t, np.int32),
        }

    def action(self, ep: Episode, t: int, *, episode_index: int = 0) -> dict[str, np.ndarray]:
        """The action sample at step t."""
        if not 0 <= t < ep.num_steps:
            raise IndexError(f"step {t} outside the episode's {ep.num_steps} steps")
        subs = ep.annotation.subtasks if ep.annotation is not None else ()
        k = ep.annotation.subtask_at(t) if ep.annotation is not None else -1
        texts = [s.text for s in subs]
        return self._sample(
            ep,
            t,
            is_action=True,
            sketch_k=k,
            history=texts[: max(k, 0)],
            subtask=texts[k] if k >= 0 else None,
            target=None,
            episode_index=episode_index,
        )

    def reasoning_plan(self, ep: Episode, t: int) -> tuple[int, int]:
        """(target subtask j, the agent's current subtask c or -1) of a reasoning sample at step t."""
        ann = ep.annotation
        if ann is None or not ann.subtasks:
            raise ValueError("reasoning samples need an annotated episode with subtasks")
        k = ann.subtask_at(t)
        if k >= 0 and ann.subtasks[k].start == t:
            return k, k - 1
        if k >= 0:
            return k, k  # scene change: re-plan the running subtask
        return 0, -1  # scene change before the first subtask: plan it

    def reasoning(self, ep: Episode, t: int, *, episode_index: int = 0) -> dict[str, np.ndarray]:
        """The reasoning sample at step t (a subtask start or a scene change)."""
        if not 0 <= t < ep.num_steps:
            raise IndexError(f"step {t} outside the episode's {ep.num_steps} steps")
        j, c = self.reasoning_plan(ep, t)
        subs = ep.annotation.subtasks
        texts = [s.text for s in subs]
        s = subs[j]
        target = format_reasoning(s.temporal, s.text, s.spatial, parse(s.sketch))
        return self._sample(
            ep,
            t,
            is_action=False,
            sketch_k=c,
            history=texts[: max(c, 0)],
            subtask=texts[c] if c >= 0 else None,
            target=target,
            episode_index=episode_index,
        )

    def __call__(self, ep: Episode, t: int, is_action: bool, *, episode_index: int = 0) -> dict[str, Any]:
        fn = self.action if is_action else self.reasoning
        return fn(ep, int(t), episode_index=episode_index)

    def episode_samples(self, ep: Episode, *, episode_index: int = 0) -> tuple[list[dict], list[dict]]:
        """(reasoning samples, action samples) of a whole episode."""
        steps = (
            ep.annotation.reasoning_steps() if ep.annotation is not None and ep.annotation.subtasks else []
        )
        reasoning = [self.reasoning(ep, t, episode_index=episode_index) for t in steps]
        action = [self.action(ep, t, episode_index=episode_index) for t in range(ep.num_steps)]
        return reasoning, action


def sample_refs(info_episodes: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(reasoning refs i32[N, 3], action refs i32[M, 3]) of rows (episode, step, is_action) from the
    per-episode index of a dataset info (`num_steps`, `reasoning_steps`), without reading episodes."""
    r, a = [], []
    for i, e in enumerate(info_episodes):
        r.extend((i, int(t), 0) for t in e.get("reasoning_steps", []))
        T = int(e["num_steps"])
        a.append(np.stack([np.full(T, i), np.arange(T), np.ones(T, int)], 1))
    reasoning = np.asarray(r, np.int32).reshape(-1, 3)
    action = np.concatenate(a).astype(np.int32) if a else np.zeros((0, 3), np.int32)
    return reasoning, action


def sketch_arrays(batch: dict[str, Any]) -> SketchArrays:
    """The `SketchArrays` (batched or not) held in a sample/batch dict's sketch/* entries."""
    return SketchArrays(**{f: batch[SKETCH_PREFIX + f] for f in SKETCH_FIELDS})


def model_batch(
    batch: dict[str, Any],
    *,
    sketch: SketchArrays | None = None,
    render_sketch: bool = True,
    color=(255, 0, 0),
    thickness=2.0,
):
    """`models.model.Batch` from a batched sample dict (jittable): the sketch (the batch's own, or
    `sketch`, e.g. perturbed by the train step) is rendered onto the reference view (slot 2) where
    `sketch_valid`, and images go from u8 to f32 in [-1, 1]. Training and the agent share this."""
    import jax.numpy as jnp

    from sketcher_jax.models.model import Batch, Observation
    from sketcher_jax.sketch import render

    images = jnp.asarray(batch["images"])
    if render_sketch:
        ref = images[:, 2]
        arrays = sketch_arrays(batch) if sketch is None else sketch
        drawn = render(ref, arrays, color=color, thickness=thickness)
        valid = jnp.asarray(batch["sketch_valid"])[:, None, None, None]
        images = images.at[:, 2].set(jnp.where(valid, drawn, ref))
    obs = Observation(
        images=images.astype(jnp.float32) / 127.5 - 1.0,
        image_mask=jnp.asarray(batch["image_mask"]),
        tokens=jnp.asarray(batch["tokens"]),
        input_mask=jnp.asarray(batch["input_mask"]),
        ar_mask=jnp.asarray(batch["ar_mask"]),
        state=jnp.asarray(batch["state"]),
    )
    return Batch(
        obs=obs,
        loss_mask=jnp.asarray(batch["loss_mask"]),
        actions=jnp.asarray(batch["actions"]),
        action_mask=jnp.asarray(batch["action_mask"]),
    )
