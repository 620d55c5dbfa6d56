"""Data pipeline throughput: episode decoding, sample/batch assembly and the grain pipelines per stage.

    python benchmarks/data_bench.py [--data DIR] [--episodes 8] [--steps 100] [--image-size 224]
        [--batch 32] [--workers 0,2] [--batches 10]

Without --data it writes a sim-like dataset (flat table colour, moving coloured squares, annotated
subtasks) of `--episodes` x `--steps` frames at `--image-size` into a temporary directory, in our
array_record format and in the TFDS/RLDS format. Sample shapes are the pi0 variant's (3 images,
256 tokens per image, max_len 1280, horizon 50, action dim 32). Rows:

  decode episode (array_record / TFDS RLDS)   whole episodes read and decoded, steps/s
  build sample (action / reasoning / text)    one sample dict (resize, tokenise, chunk, sketch arrays)
  assemble batch                              `--batch` samples built and stacked (what grain's batch does)
  stage 3 / 2 / 1 pipeline, N workers         samples/s out of the grain iterator (`measure_throughput`)
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sketcher_jax.data import (  # noqa: E402  # noqa: E402
    Annotation,
    Episode,
    EpisodeReader,
    PipelineConfig,
    SampleBuilder,
    SampleConfig,
    Subtask,
    corpora,
    measure_throughput,
    rlds,
    write_dataset,
)
from sketcher_jax.sketch import Sketch  # noqa: E402
from sketcher_jax.text import SequenceBuilder, Tokenizer  # noqa: E402


def sim_like_episode(seed: int, T: int, size: int) -> Episode:
    """Flat background + two coloured squares moving one after the other; two annotated subtasks."""
    rng = np.random.default_rng(seed)
    s = size // 8
    base = np.empty((T, size, size, 3), np.uint8)
    base[:] = (158, 128, 97)
    wrist = np.empty_like(base)
    wrist[:] = (60, 60, 70)
    paths = rng.uniform(s, size - 2 * s, (2, 2, 2))
    half = T // 2
    for t in range(T):
        for k in range(2):
            f = np.clip((t - k * half) / half, 0, 1)
            x, y = (paths[k, 0] + f * (paths[k, 1] - paths[k, 0])).astype(int)
            base[t, y : y + s, x : x + s] = (200, 40, 40) if k == 0 else (40, 40, 200)
            wrist[t, y : y + s, x : x + s] = (200, 40, 40) if k == 0 else (40, 40, 200)
    subs = []
    for k, (a, b) in enumerate(((0, half), (half, T))):
        (x0, y0), (x1, y1) = paths[k].round()
        sk = Sketch(
            boxes=((x0, y0, x0 + s, y0 + s),),
            points=((x0 + s / 2, y0 + s / 2),),
            star_points=((x1 + s / 2, y1 + s / 2),),
            arrows=((x0 + s / 2, y0 + s / 2, x1 + s / 2, y1 + s / 2),),
        )
        obj = "red block" if k == 0 else "blue block"
        subs.append(
            Subtask(
                a,
                b,
                f"pick up the {obj} and move it to the right spot",
                sk.to_json(),
                temporal="The task is to move both blocks. I can see a red block and a blue block. "
                f"Next: the {obj}.",
                spatial=f"The box marks the {obj}, the point is the grasp, the star its goal.",
            )
        )
    return Episode(
        base_rgb=base,
        wrist_rgb=wrist,
        state=rng.normal(size=(T, 8)).astype(np.float32),
        action=rng.normal(size=(T, 7)).astype(np.float32),
        language_instruction="move the red block and then the blue block",
        annotation=Annotation(subtasks=tuple(subs), scene_changes=(T // 4,)),
    )


def timeit(fn, n: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=None, help="an existing episode dataset (default: a generated one)")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--workers", default="0,2")
    p.add_argument("--batches", type=int, default=10)
    a = p.parse_args(argv)
    workers = [int(w) for w in a.workers.split(",")]
    tmp = tempfile.TemporaryDirectory(prefix="data_bench_")
    root = Path(tmp.name)
    rows: list[tuple[str, str, str]] = []

    t0 = time.perf_counter()
    if a.data:
        data = Path(a.data)
        eps = [EpisodeReader(data)[i] for i in range(min(a.episodes, len(EpisodeReader(data))))]
    else:
        eps = [sim_like_episode(i, a.steps, a.image_size) for i in range(a.episodes)]
        data = root / "episodes"
        write_dataset(data, eps)
    rlds_dir = root / "rlds"
    t1 = time.perf_counter()
    rlds.write_rlds(rlds_dir, eps)
    t_rlds_write = time.perf_counter() - t1
    print(
        f"datasets ready in {time.perf_counter() - t0:.1f} s (TFDS write {t_rlds_write:.1f} s)",
        file=sys.stderr,
    )
    steps = eps[1].num_steps  # the decoded episode below
    size = eps[0].base_rgb.shape[1]
    mb = lambda d: sum(f.stat().st_size for f in Path(d).iterdir() if f.is_file()) / 2**20  # noqa: E731
    rows.append(
        (
            "dataset size (array_record / TFDS RLDS)",
            f"{mb(data):.1f} / {mb(rlds_dir):.1f} MiB",
            f"{len(eps)} episodes, {sum(e.num_steps for e in eps)} steps",
        )
    )

    reader, rreader = EpisodeReader(data), rlds.RLDSReader(rlds_dir, mapping="sketcher")
    dt = timeit(lambda: reader[1], 3)
    rows.append(("decode episode (array_record)", f"{steps / dt:,.0f} steps/s", f"{dt * 1e3:.1f} ms/episode"))
    dt = timeit(lambda: rreader[1], 3)
    rows.append(
        ("decode episode (TFDS RLDS, no TF)", f"{steps / dt:,.0f} steps/s", f"{dt * 1e3:.1f} ms/episode")
    )
    rows.append(
        ("write TFDS RLDS (PNG encode)", f"{sum(e.num_steps for e in eps) / t_rlds_write:,.0f} steps/s", "")
    )

    seq = SequenceBuilder(Tokenizer(), max_len=1280, tokens_per_image=256, action_tokens=51)
    scfg = SampleConfig(action_horizon=50, image_size=224, action_dim=32)
    builder = SampleBuilder(seq, scfg, reader.norm_stats())
    ep = reader[0]
    dt = timeit(lambda: builder.action(ep, 7), 20)
    rows.append(("build sample (action)", f"{1 / dt:,.0f} samples/s", f"{dt * 1e3:.2f} ms"))
    dt = timeit(lambda: builder.reasoning(ep, ep.annotation.subtasks[1].start), 20)
    rows.append(("build sample (reasoning)", f"{1 / dt:,.0f} samples/s", f"{dt * 1e3:.2f} ms"))
    s1 = corpora.stage1_samples(ep, image_size=224)
    tb = corpora.TextSampleBuilder(seq, scfg)
    dt = timeit(lambda: tb(s1[0]), 20)
    rows.append(("build sample (stage-1 text)", f"{1 / dt:,.0f} samples/s", f"{dt * 1e3:.2f} ms"))

    def assemble():
        samples = [builder.action(ep, t % steps) for t in range(a.batch)]
        return {k: np.stack([s[k] for s in samples]) for k in samples[0]}

    dt = timeit(assemble, 3)
    nbytes = sum(v.nbytes for v in assemble().values())
    rows.append(
        (
            f"assemble batch of {a.batch} (action)",
            f"{a.batch / dt:,.0f} samples/s",
            f"{dt * 1e3:.0f} ms, {nbytes / 2**20:.1f} MiB",
        )
    )

    cfg = PipelineConfig(batch_size=a.batch, samples=scfg, shard_index=0, shard_count=1)
    corpus = corpora.ensure_corpus(data, root / "corpora", image_size=224)
    makers = {
        "stage 3 pipeline (mode-balanced)": lambda n: corpora.stage_dataset(3, data, seq, _w(cfg, n))[0],
        "stage 2 pipeline (reasoning only)": lambda n: corpora.reasoning_dataset(data, seq, _w(cfg, n)),
        "stage 1 pipeline (text corpus)": lambda n: corpora.text_dataset([corpus], seq, _w(cfg, n)),
    }
    for name, make in makers.items():
        res = measure_throughput(make, workers, num_batches=a.batches, warmup=2)
        for n, v in res.items():
            rows.append((f"{name}, {n} workers", f"{v:,.0f} samples/s", f"batch {a.batch}"))

    print(
        f"\nmachine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; "
        f"images {size} px -> 224 px"
    )
    w = max(len(r[0]) for r in rows)
    print(f"| {'measurement':{w}} | rate | detail |\n|{'-' * (w + 2)}|---|---|")
    for r in rows:
        print(f"| {r[0]:{w}} | {r[1]} | {r[2]} |")
    tmp.cleanup()
    return 0


def _w(cfg: PipelineConfig, n: int) -> PipelineConfig:
    import dataclasses

    return dataclasses.replace(cfg, num_workers=n)


if __name__ == "__main__":
    raise SystemExit(main())
