"""Throughput of stage-3 sketch augmentation + rendering: `perturb` + `render` of full sketches.

    python benchmarks/sketch_bench.py [--batch 256] [--size 224] [--iters 20]

Times one jitted call of vmap(perturb) + render for a batch of sketches that fill the default
SketchSpec (4 boxes, 8 points, 4 stars, 4 arrows, 4 dashed arrows, 4 rotations), and each part
alone; prints sketches/s. Run on CPU and GPU; results go to benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from sketcher_jax import sketch


def full_sketch(rng: np.random.Generator, size: int) -> sketch.Sketch:
    """A random sketch with every slot of the default spec used; arrows anchored to points."""
    spec = sketch.SketchSpec()

    def pt():
        return tuple(rng.uniform(8, size - 8, 2).round())

    points = [pt() for _ in range(spec.max_points)]
    boxes = []
    for _ in range(spec.max_boxes):
        x1, y1 = rng.uniform(0, size * 0.7, 2).round()
        w, h = rng.uniform(10, size * 0.3, 2).round()
        boxes.append((x1, y1, x1 + w, y1 + h))
    return sketch.Sketch(
        boxes=boxes,
        points=points,
        star_points=[pt() for _ in range(spec.max_star_points)],
        arrows=[points[i] + pt() for i in range(spec.max_arrows)],
        jagged_arrows=[pt() + points[i + 4] for i in range(spec.max_jagged_arrows)],
        rotations=[
            sketch.Rotation("xyz"[i % 3], ("cw", "ccw")[i % 2], points[i]) for i in range(spec.max_rotations)
        ],
    )


def timeit(fn, *args, iters: int) -> float:
    jax.block_until_ready(fn(*args))  # compile + warm up
    t0 = time.perf_counter()
    for _ in range(iters):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / iters


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--iters", type=int, default=20)
    args = ap.parse_args()

    rng = np.random.default_rng(0)
    n, s = args.batch, args.size
    arrays = jax.device_put(
        sketch.stack([sketch.to_arrays(full_sketch(rng, s), width=s, height=s) for _ in range(n)])
    )
    images = jax.device_put(rng.integers(0, 255, (n, s, s, 3), dtype=np.uint8))
    keys = jax.random.split(jax.random.key(0), n)

    perturb = jax.jit(jax.vmap(sketch.perturb))
    render = jax.jit(sketch.render)

    @jax.jit
    def both(keys, arrays, images):
        return sketch.render(images, jax.vmap(sketch.perturb)(keys, arrays))

    rows = [
        ("perturb", timeit(perturb, keys, arrays, iters=args.iters)),
        ("render", timeit(render, images, arrays, iters=args.iters)),
        ("perturb + render", timeit(both, keys, arrays, images, iters=args.iters)),
    ]
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, batch {n}, {s}x{s}")
    print(f"{'stage':<18} {'ms/batch':>10} {'sketches/s':>12}")
    for name, sec in rows:
        print(f"{name:<18} {sec * 1e3:>10.2f} {n / sec:>12,.0f}")


if __name__ == "__main__":
    main()
