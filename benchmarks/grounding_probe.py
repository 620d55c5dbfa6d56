"""Grounding probe: can a randomly initialised vision tower of a variant learn, from the base view alone,
where the object to move is (the centre of the first sketch box), given only its colour?

    python benchmarks/grounding_probe.py --data DIR [--variant mini] [--steps 1000] [--held-out 50]

It trains the variant's `VisionEncoder` plus an attention-pooling head whose query is the colour word of
the subtask ("place the <colour> block ..."), with an L1 loss in pixels, on the frames before the grasp
of the first annotated subtask of every episode; the last `--held-out` episodes are held out. It prints
the pixel error on training and held-out frames every 200 steps next to the error of the mean guess.
Why: when the full model's sketch and chunk ignore the image (RESULTS.md, issue 14), this separates "the
tower cannot learn the mapping from this data" from "the joint objective does not make it learn it".
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def frames(path: str, max_frames: int):
    """(images u8[N, S, S, 3], colour ids i32[N], box centres f32[N, 2] px, episode ids i32[N])."""
    from mjx_envs.scene import COLOR_NAMES
    from sketcher_jax.data import EpisodeReader
    from sketcher_jax.sketch import parse

    reader = EpisodeReader(path)
    imgs, cols, centres, eps = [], [], [], []
    for e in range(len(reader)):
        ep = reader[e]
        sub = ep.annotation.subtasks[0]
        match = re.search(r"the (\w+) block", sub.text)
        boxes = parse(sub.sketch).boxes
        if match is None or match.group(1) not in COLOR_NAMES or not boxes:
            continue
        x1, y1, x2, y2 = boxes[0]
        for t in range(min(max_frames, sub.end)):  # the object rests where the box is until the grasp
            imgs.append(ep.base_rgb[t])
            cols.append(COLOR_NAMES.index(match.group(1)))
            centres.append(((x1 + x2) / 2, (y1 + y2) / 2))
            eps.append(e)
    if not imgs:
        raise SystemExit(f"{path}: no subtask names a block colour; the probe needs a block task")
    return np.stack(imgs), np.asarray(cols), np.asarray(centres, np.float32), np.asarray(eps)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--data", required=True, help="episode dataset of a block task (place_a2b_*, stack_blocks)"
    )
    p.add_argument("--variant", default="mini", help="model variant whose vision tower is probed")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--held-out", type=int, default=50, help="last episodes kept for evaluation")
    p.add_argument("--frames", type=int, default=10, help="frames per episode (from the first)")
    a = p.parse_args(argv)

    import flax.linen as nn
    import jax
    import jax.numpy as jnp
    import optax

    from mjx_envs.scene import COLOR_NAMES
    from sketcher_jax.models import get_model_config, siglip

    vcfg = get_model_config(a.variant).vision
    imgs, cols, centres, eps = frames(a.data, a.frames)
    if imgs.shape[1] != vcfg.image_size:
        raise SystemExit(f"{a.data} is {imgs.shape[1]} px; the {a.variant} tower takes {vcfg.image_size} px")
    S, D = vcfg.image_size, 128
    train_i = np.flatnonzero(eps < eps.max() + 1 - a.held_out)
    test_i = np.flatnonzero(eps >= eps.max() + 1 - a.held_out)
    if not len(train_i):
        raise SystemExit(f"{a.data}: {eps.max() + 1} usable episodes, not more than --held-out {a.held_out}")

    class Probe(nn.Module):
        @nn.compact
        def __call__(self, images, colour):  # u8[B, S, S, 3], i32[B] -> centre f32[B, 2] / S
            x = images.astype(jnp.float32)[:, None] / 127.5 - 1.0
            tokens = siglip.VisionEncoder(vcfg, out_width=D)(x)  # [B, P, D]
            query = nn.Embed(len(COLOR_NAMES), D)(colour)
            weights = jax.nn.softmax(jnp.einsum("bpd,bd->bp", nn.Dense(D)(tokens), query) / np.sqrt(D))
            pooled = jnp.einsum("bp,bpd->bd", weights, nn.Dense(D)(tokens))
            return nn.Dense(2)(nn.gelu(nn.Dense(D)(pooled)))

    model = Probe()
    params = model.init(jax.random.key(0), imgs[:2], cols[:2])
    opt = optax.adamw(
        optax.warmup_cosine_decay_schedule(0.0, a.lr, min(100, a.steps // 10), a.steps), weight_decay=0.05
    )
    opt_state = opt.init(params)

    @jax.jit
    def step(params, opt_state, x, c, y):
        loss, g = jax.value_and_grad(lambda p: jnp.mean(jnp.abs(model.apply(p, x, c) - y / S)))(params)
        updates, opt_state = opt.update(g, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    predict = jax.jit(lambda p, x, c: model.apply(p, x, c) * S)

    def error(idx):
        out = np.concatenate([np.asarray(predict(params, imgs[j], cols[j])) for j in np.array_split(idx, 8)])
        return float(np.abs(out - centres[idx]).mean())

    mean_guess = float(np.abs(centres[test_i] - centres[train_i].mean(0)).mean())
    print(f"{a.variant} tower {vcfg}; {len(train_i)} training / {len(test_i)} held-out frames at {S} px")
    print(f"mean guess: {mean_guess:.2f} px mean abs error per coordinate (held-out)")
    print("| step | train px | held-out px | s |\n|---|---|---|---|")
    rng, t0 = np.random.default_rng(0), time.time()
    for s in range(a.steps + 1):
        i = rng.choice(train_i, a.batch)
        params, opt_state, _ = step(params, opt_state, imgs[i], cols[i], centres[i])
        if s % 200 == 0 or s == a.steps:
            print(
                f"| {s} | {error(train_i[:512]):.2f} | {error(test_i):.2f} | {time.time() - t0:.0f} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
