"""Stage 0 for models trained from scratch: pre-train the vision tower to locate the objects subtasks name.

    python -m train.pretrain_vision --config configs/stage1.py:small --data DIR --out EXPORT [--steps 2000]
    python -m train.main --config configs/stage1.py:small --config.init_from=EXPORT ...

Why: the paper starts from a pretrained SigLIP. A randomly initialised tower trained through the whole
model's text + flow objective forms no image pathway within a few thousand updates (benchmarks/RESULTS.md,
issue 14), while the same tower trained alone to regress the named object's position learns it from a few
tens of thousands of frames. This stage does that regression, then writes an export whose `img` subtree is
the trained tower and every other group exactly `train.main`'s fresh init, for `--config.init_from`.

Targets come from the dataset's annotations: for each subtask whose sketch has a box and whose text names
an object ("... the red block ..."), the frames from its keyframe until the object can have moved
(`frames` steps, at most the subtask's end) with the box centre as the target. The query is the object's
two-word label ("red block"), from a vocabulary built from the data. A sketch's second box, where it has one
(`mjx_envs.generate --reference-box`: the object the goal is placed against, named second: "... left of the
yellow block"), is a second query on the same frames.
With `sketch=True` the same frames are also drawn with the subtask's sketch exactly as stage 3 draws the
model's sketch image, and asked for the named objects again (the drawn lines must not hide them) and for
the sketch's own primitives: the (first) box ("sketch box") and the goal star ("sketch goal"), with no
colour word. A frozen tower that has never seen
a drawn sketch cannot show the action expert where it points (the sketch swap moved the chunk by 2-6 mm
in GPU call 3, benchmarks/RESULTS.md); this gives the sketch image an image pathway of its own.

The head is an attention pool over the tower's tokens with the label's embedding as its query, then an
MLP to (x, y); loss L1 in pixels / S plus `PATCH_CE` x the cross-entropy of the pool's attention against
the patch that holds the centre. The last `held_out` episodes are held out and their error printed next
to the mean guess. SIGTERM / SIGINT end the updates early; the export is then written with the tower as
it is (its log says where it stopped), so a time limit never throws the stage away.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import threading
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from absl import flags
from ml_collections import config_flags

from sketcher_jax import checkpoints, cli, sharding
from sketcher_jax.cli import stop_on_signals
from sketcher_jax.data import DatasetError, EpisodeReader
from sketcher_jax.data.samples import rescale, resize
from sketcher_jax.model_inputs import SKETCH_COLOR, SKETCH_THICKNESS
from sketcher_jax.models import ModelConfig, siglip
from sketcher_jax.sketch import SketchArrays, SketchError, SketchSpec, parse, render, to_arrays
from train.model import make_model

_LABEL = re.compile(r"\bthe (\w+ \w+)")
SKETCH_SPEC = SketchSpec()  # room for every primitive an annotated subtask draws
SKETCH_BOX, SKETCH_GOAL = "sketch box", "sketch goal"  # queries for the drawn sketch's primitives
# Weight of the patch cross-entropy beside the L1 regression. Without it the pool starts uniform, the
# regression can only learn the mean guess, and the tower sits there for 1,000 updates or more (a `small`
# run on the GPU never left it in 2,250; benchmarks/RESULTS.md, GPU call 4): the per-patch target gives
# the attention, and so the tower's tokens, a direct gradient towards the named object from the start.
PATCH_CE = 0.1
CLIP_NORM = 1.0  # global gradient-norm clip of the stage-0 updates


@dataclasses.dataclass(frozen=True)
class GroundingFrames:
    """images u8[M, S, S, 3] (plain and sketch-drawn frames); per target row: image i32[N] (index into
    `images`), query i32[N] (index into `labels`), centre f32[N, 2] px, episode i32[N], drawn bool[N]
    (the image has the sketch on it)."""

    images: np.ndarray
    image: np.ndarray
    query: np.ndarray
    centre: np.ndarray
    episode: np.ndarray
    drawn: np.ndarray
    labels: tuple[str, ...]

    def split(self, held_out: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices of (training, held-out) rows: the last `held_out` episodes are held out."""
        cut = int(self.episode.max()) + 1 - held_out
        return np.flatnonzero(self.episode < cut), np.flatnonzero(self.episode >= cut)

    def kind(self, idx: np.ndarray, kind: str) -> np.ndarray:
        """The rows of `idx` of one kind: "object" (a named object on a plain frame, the number stage 0
        has always reported) or "sketch" (a drawn primitive's query)."""
        ids = [self.labels.index(x) for x in (SKETCH_BOX, SKETCH_GOAL) if x in self.labels]
        primitive = np.isin(self.query[idx], ids)
        return idx[primitive] if kind == "sketch" else idx[~primitive & ~self.drawn[idx]]


@jax.jit
def _draw(frames: jax.Array, arrays: SketchArrays) -> jax.Array:
    """u8[F, S, S, 3] with one sketch drawn on every frame, as `model_inputs.model_batch` draws it."""
    return render(frames, arrays, color=SKETCH_COLOR, thickness=SKETCH_THICKNESS)


def grounding_frames(
    data: str | Path, image_size: int, frames: int = 10, sketch: bool = True
) -> GroundingFrames:
    """The located-object frames of an annotated episode dataset (see the module docstring)."""
    reader = EpisodeReader(data)
    images: list[np.ndarray] = []
    rows: list[tuple[int, str, tuple[float, float], int, bool]] = []
    for e in range(len(reader)):
        ep = reader[e]
        if ep.annotation is None:
            continue
        H, W = ep.base_rgb.shape[1:3]
        for sub in ep.annotation.subtasks:
            try:
                sk = rescale(parse(sub.sketch), image_size / W, image_size / H)
            except SketchError:
                continue
            # the objects the text names, in order, with the sketch's boxes (moved object, then reference)
            named = [
                (m, ((x1 + x2) / 2, (y1 + y2) / 2))
                for m, (x1, y1, x2, y2) in zip(_LABEL.findall(sub.text), sk.boxes)
            ]
            if not named:
                continue
            centre = named[0][1]
            k = sub.keyframe_step
            plain = np.stack([resize(ep.base_rgb[t], image_size) for t in range(k, min(k + frames, sub.end))])
            for img in plain:  # the objects rest until the grasp
                rows += [(len(images), name, c, e, False) for name, c in named]
                images.append(img)
            if not sketch:
                continue
            try:
                arrays = to_arrays(sk, SKETCH_SPEC, width=image_size, height=image_size)
            except SketchError:
                continue
            pad = np.concatenate([plain, np.repeat(plain[-1:], frames - len(plain), 0)])  # one jit shape
            for img in np.asarray(_draw(pad, arrays))[: len(plain)]:
                i = len(images)
                rows += [(i, name, c, e, True) for name, c in named] + [(i, SKETCH_BOX, centre, e, True)]
                rows += [(i, SKETCH_GOAL, tuple(sk.star_points[0]), e, True)] if sk.star_points else []
                images.append(img)
    if not rows:
        raise ValueError(
            f"{data}: no subtask both names an object ('the <colour> <object>') and has a sketch box; "
            "vision pre-training needs annotated episodes of object tasks"
        )
    labels = tuple(sorted({r[1] for r in rows}))
    return GroundingFrames(
        images=np.stack(images),
        image=np.asarray([r[0] for r in rows], np.int32),
        query=np.asarray([labels.index(r[1]) for r in rows], np.int32),
        centre=np.asarray([r[2] for r in rows], np.float32),
        episode=np.asarray([r[3] for r in rows], np.int32),
        drawn=np.asarray([r[4] for r in rows], bool),
        labels=labels,
    )


class LocateHead(nn.Module):
    """The model's vision tower (`img`, same parameter tree) + a label-query attention pool -> (x, y) / S,
    and the pool's logits over the patches (supervised with the patch that holds the centre, `PATCH_CE`)."""

    config: ModelConfig
    num_labels: int
    width: int = 128

    @nn.compact
    def __call__(self, images: jax.Array, query: jax.Array) -> tuple[jax.Array, jax.Array]:
        """images u8[B, S, S, 3], query i32[B] -> (f32[B, 2] the centre in units of the image size,
        f32[B, P] the attention logits over the patches, row-major)."""
        c = self.config
        x = images.astype(jnp.float32)[:, None] / 127.5 - 1.0  # [B, 1, S, S, 3] in [-1, 1], as the model
        tokens = siglip.VisionEncoder(
            c.vision, out_width=c.backbone.width, dtype=c.compute_dtype, scan=c.scan, name="img"
        )(x).astype(jnp.float32)  # [B, P, D]
        q = nn.Embed(self.num_labels, self.width)(query)  # [B, w]
        logits = jnp.einsum("bpw,bw->bp", nn.Dense(self.width)(tokens), q) / np.sqrt(self.width)
        pooled = jnp.einsum("bp,bpw->bw", jax.nn.softmax(logits), nn.Dense(self.width)(tokens))
        return nn.Dense(2)(nn.gelu(nn.Dense(self.width)(pooled))), logits


def patch_index(centre: jax.Array, image_size: int, patch: int) -> jax.Array:
    """i32[B]: the row-major index of the patch that holds each centre f32[B, 2] (x, y px)."""
    g = image_size // patch
    col, row = (jnp.clip(centre[:, i] // patch, 0, g - 1).astype(jnp.int32) for i in (0, 1))
    return row * g + col


def pretrain_vision(
    model,
    data: GroundingFrames,
    tower: dict,
    *,
    steps: int,
    batch_size: int = 64,
    lr: float = 1e-3,
    held_out: int = 50,
    seed: int = 0,
    mesh: jax.sharding.Mesh | None = None,
    stop: threading.Event | None = None,
    log=print,
) -> tuple[dict, list[dict]]:
    """Trains `LocateHead` on `data` from `tower` (the `img` subtree of `model`'s params); returns (the
    trained tower, the evaluation rows {step, train_px, held_out_px, sketch_held_out_px, seconds} logged
    every `steps // 10` and at the last update; `*_px` = named objects on plain frames, `sketch_*` = the
    drawn primitives, NaN without them). Setting `stop` ends the updates after the current one."""
    cfg: ModelConfig = model.config
    S = cfg.vision.image_size
    if data.images.shape[1] != S:
        raise ValueError(f"frames are {data.images.shape[1]} px; the {cfg.vision} tower takes {S} px")
    mesh = mesh or sharding.make_mesh()
    rep, shard = sharding.replicated(mesh), sharding.batch_sharding(mesh)
    if batch_size % (mesh.shape["data"] * mesh.shape["fsdp"]):
        raise ValueError(f"batch_size {batch_size} does not divide over the mesh {dict(mesh.shape)}")
    train_i, test_i = data.split(held_out)
    if not len(train_i):
        raise ValueError(f"{int(data.episode.max()) + 1} usable episodes, not more than held_out={held_out}")
    head = LocateHead(cfg, len(data.labels))
    params = jax.jit(head.init, out_shardings=rep)(jax.random.key(seed), data.images[:1], data.query[:1])
    params = {**params["params"], "img": jax.device_put(tower, rep)}
    # Clipped: at `small` (ViT-S, 112 px, LR 1e-3) unclipped updates threw the tower back to the mean
    # guess after it had left it (GPU, held-out 12.6 px at step 1,200, 18.4 px at 1,600).
    schedule = optax.warmup_cosine_decay_schedule(0.0, lr, max(1, min(200, steps // 10)), steps)
    tx = optax.chain(optax.clip_by_global_norm(CLIP_NORM), optax.adamw(schedule, weight_decay=1e-4))
    opt_state = jax.jit(tx.init, out_shardings=rep)(params)

    patch = cfg.vision.patch_size

    def loss_fn(p, x, q, y):
        xy, logits = head.apply({"params": p}, x, q)
        ce = optax.softmax_cross_entropy_with_integer_labels(logits, patch_index(y, S, patch))
        return jnp.mean(jnp.abs(xy - y / S)) + PATCH_CE * jnp.mean(ce)

    @jax.jit
    def step(p, o, x, q, y):
        loss, g = jax.value_and_grad(loss_fn)(p, x, q, y)
        updates, o = tx.update(g, o, p)
        return optax.apply_updates(p, updates), o, loss

    predict = jax.jit(lambda p, x, q: head.apply({"params": p}, x, q)[0] * S)

    def error(idx: np.ndarray) -> float:
        if not len(idx):
            return float("nan")
        out = [predict(params, data.images[data.image[j]], data.query[j]) for j in np.array_split(idx, 8)]
        return float(np.abs(np.concatenate([np.asarray(o) for o in out]) - data.centre[idx]).mean())

    obj_train, obj_test, sketch_test = (
        data.kind(train_i, "object"),
        data.kind(test_i, "object"),
        data.kind(test_i, "sketch"),
    )
    mean = data.centre[obj_train].mean(0)
    log(
        f"vision pre-training: {len(train_i)} training / {len(test_i)} held-out targets on "
        f"{len(data.images)} frames at {S} px, labels {list(data.labels)}; "
        f"mean guess {np.abs(data.centre[obj_test] - mean).mean():.2f} px"
    )
    rng, rows, t0 = np.random.default_rng(seed), [], time.perf_counter()
    every = max(1, steps // 10)
    for s in range(1, steps + 1):
        i = rng.choice(train_i, batch_size)
        x, q, y = (
            jax.device_put(a, shard) for a in (data.images[data.image[i]], data.query[i], data.centre[i])
        )
        params, opt_state, _ = step(params, opt_state, x, q, y)
        last = s == steps or (stop is not None and stop.is_set())
        if s % every == 0 or last:
            r = {"step": s, "train_px": error(obj_train[:512]), "held_out_px": error(obj_test)}
            r["sketch_held_out_px"] = error(sketch_test)
            rows.append({**r, "seconds": time.perf_counter() - t0})
            log(
                f"  step {s}: train {r['train_px']:.2f} px, held-out {r['held_out_px']:.2f} px"
                + (f", sketch held-out {r['sketch_held_out_px']:.2f} px" if len(sketch_test) else "")
            )
        if last:
            if s < steps:
                log(f"  stopped by a signal after {s} of {steps} steps; exporting the tower as it is")
            break
    return jax.device_get(params["img"]), rows


def _define_flags() -> None:
    """Flags of the CLI, defined only when run as a program (`train.main` defines `--config` too)."""
    config_flags.DEFINE_config_file("config", None, "configs/stage1.py[:variant] of the run to start")
    flags.DEFINE_string("data", None, "annotated episode dataset (python -m mjx_envs.generate)")
    flags.DEFINE_string("out", None, "export to write, for --config.init_from")
    flags.DEFINE_integer("steps", 2000, "updates")
    flags.DEFINE_integer("batch", 64, "frames per update")
    flags.DEFINE_float("lr", 1e-3, "peak learning rate (warmup + cosine)")
    flags.DEFINE_integer("held_out", 50, "last episodes kept for evaluation")
    flags.DEFINE_integer("frames", 10, "frames per subtask, from its keyframe")
    flags.DEFINE_bool("sketch", True, "also locate the drawn sketch's box and goal on sketch-drawn frames")
    flags.mark_flags_as_required(["config", "data", "out"])


def main(argv) -> None:
    del argv
    F = flags.FLAGS
    cfg = F.config
    _, model = make_model(cfg)
    data = grounding_frames(F.data, model.config.vision.image_size, F.frames, sketch=F.sketch)
    params = jax.device_get(model.init(jax.random.key(cfg.seed)))  # what train.main starts from
    signals = stop_on_signals(threading.Event(), logging.getLogger("train"), "exporting the tower as it is")
    with signals as stop:
        params["img"], rows = pretrain_vision(
            model,
            data,
            params["img"],
            steps=F.steps,
            batch_size=F.batch,
            lr=F.lr,
            held_out=F.held_out,
            seed=cfg.seed,
            stop=stop,
        )
    extra = {"pretrain_vision": {"data": str(F.data), "labels": list(data.labels), "log": rows}}
    out = checkpoints.save_export(F.out, params, model.config, extra=extra, overwrite=True)
    print(json.dumps({"export": str(out), **rows[-1]}))


if __name__ == "__main__":
    _define_flags()
    cli.run_absl(main, (ValueError, DatasetError))  # ConfigError and bad sizes are ValueErrors
