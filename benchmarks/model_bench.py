"""Full-size model measurements: one training step and batch-1 inference latency.

    python benchmarks/model_bench.py [--variant pi0] [--batches 8,32] [--text-len 256] [--iters 5]

Training step = loss + grad (flow matching + text CE, remat per the config) + AdamW update,
jitted with donated params/optimizer state. Prints peak device memory, step time and MFU.
MFU uses *model* FLOPs (6 x params x tokens for every matmul that touches a token, plus
attention score/value FLOPs x 3; remat's recomputation is not counted) against a peak of
`--peak-tflops` (989 = H100 SXM dense bf16).

Latency (batch 1, `--latency-images` images, bf16 params): prefill, one reasoning decode
step, one action chunk (10 Euler steps with the prefix cache).
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from sketcher_jax.models import Batch, SketcherModel, get_model_config
from sketcher_jax.models.config import ModelConfig
from sketcher_jax.models.flops import train_flops_per_sample


def make_batch(model: SketcherModel, batch: int, text_len: int, prefix: int, seed: int = 0) -> Batch:
    """A mixed batch: even samples reasoning (targets after the prefix), odd samples action."""
    c = model.config
    rng = np.random.default_rng(seed)
    b = model.dummy_batch(batch, text_len)
    tokens = rng.integers(7, c.vocab_size, (batch, text_len)).astype(np.int32)
    is_action = np.arange(batch) % 2 == 1
    ar = np.zeros((batch, text_len), bool)
    ar[~is_action, prefix:] = True
    ar[is_action, prefix] = True
    valid = np.ones((batch, text_len), bool)
    valid[is_action, prefix + 1 :] = False
    action_mask = np.broadcast_to(is_action[:, None, None], b.actions.shape)
    obs = b.obs.replace(
        images=jnp.asarray(rng.uniform(-1, 1, b.obs.images.shape), jnp.float32),
        tokens=jnp.asarray(np.where(valid, tokens, 0)),
        input_mask=jnp.asarray(valid),
        ar_mask=jnp.asarray(ar),
        state=jnp.asarray(rng.normal(size=b.obs.state.shape), jnp.float32),
    )
    return Batch(
        obs=obs,
        loss_mask=jnp.asarray(ar & valid),
        actions=jnp.asarray(rng.normal(size=b.actions.shape), jnp.float32),
        action_mask=jnp.asarray(action_mask),
    )


def _time(fn, *args, iters: int) -> float:
    """Median seconds per call, after one warm-up call."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_train(cfg: ModelConfig, batches: list[int], text_len: int, iters: int, peak: float) -> list[dict]:
    model = SketcherModel(cfg)
    opt = optax.adamw(1e-5, weight_decay=0.05)
    rows = []
    for b in batches:
        params = jax.jit(model.init)(jax.random.key(0))
        state = jax.jit(opt.init)(params)
        batch = make_batch(model, b, text_len, prefix=text_len // 4)

        def step(params, state, batch, rng):
            (loss, _), grads = jax.value_and_grad(model.loss, has_aux=True)(params, batch, rng)
            updates, state = opt.update(grads, state, params)
            return optax.apply_updates(params, updates), state, loss

        jstep = jax.jit(step, donate_argnums=(0, 1))
        t0 = time.perf_counter()
        try:
            compiled = jstep.lower(params, state, batch, jax.random.key(1)).compile()
        except Exception as e:  # e.g. RESOURCE_EXHAUSTED: report the row and go on with the next batch
            rows.append(dict(batch=b, error=f"{type(e).__name__}: {str(e)[:160]}"))
            del params, state
            continue
        compile_s = time.perf_counter() - t0
        mem = compiled.memory_analysis()
        params, state, loss = compiled(params, state, batch, jax.random.key(1))
        jax.block_until_ready(loss)
        times = []
        for i in range(iters):
            t0 = time.perf_counter()
            params, state, loss = compiled(params, state, batch, jax.random.key(2 + i))
            jax.block_until_ready(loss)
            times.append(time.perf_counter() - t0)
        sec = statistics.median(times)
        stats = jax.devices()[0].memory_stats() or {}
        flops = train_flops_per_sample(cfg, text_len) * b
        rows.append(
            dict(
                batch=b,
                step_s=sec,
                compile_s=compile_s,
                peak_gib=stats.get("peak_bytes_in_use", 0) / 2**30,
                temp_gib=getattr(mem, "temp_size_in_bytes", 0) / 2**30,
                tflops=flops / sec / 1e12,
                mfu=flops / sec / (peak * 1e12),
                loss=float(loss),
            )
        )
        del params, state, compiled, jstep
    return rows


def bench_latency(cfg: ModelConfig, images: int, prefix_len: int, iters: int) -> dict:
    cfg = cfg.replace(num_images=images, param_dtype="bfloat16")
    model = SketcherModel(cfg)
    params = jax.jit(model.init)(jax.random.key(0))
    rng = np.random.default_rng(0)
    b = model.dummy_batch(1, prefix_len)
    obs = b.obs.replace(  # a prefix-only observation: images + prefix text, no gate yet
        images=jnp.asarray(rng.uniform(-1, 1, b.obs.images.shape), jnp.float32),
        tokens=jnp.asarray(rng.integers(7, cfg.vocab_size, (1, prefix_len)), jnp.int32),
    )
    prefill = jax.jit(model.prefill, static_argnums=2)
    decode = jax.jit(model.decode_step)
    sample = jax.jit(lambda p, c, s, k: model.sample_actions(p, c, s, k, num_steps=10))
    cache, _ = prefill(params, obs, 64)
    gate = jnp.full((1,), cfg.boa_id, jnp.int32)
    _, cache_gate = decode(params, cache, gate)
    return dict(
        prefill_ms=1e3 * _time(prefill, params, obs, 64, iters=iters),
        decode_ms=1e3 * _time(decode, params, cache, gate, iters=iters),
        actions_ms=1e3 * _time(sample, params, cache_gate, obs.state, jax.random.key(0), iters=iters),
        prefix_tokens=cfg.image_tokens + prefix_len,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="pi0")
    ap.add_argument("--batches", default="8,32")
    ap.add_argument("--text-len", type=int, default=256)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--peak-tflops", type=float, default=989.0)
    ap.add_argument("--latency-images", type=int, default=4)
    ap.add_argument("--latency-prefix", type=int, default=64)
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--skip-latency", action="store_true")
    args = ap.parse_args()
    cfg = get_model_config(args.variant)
    dev = jax.devices()[0]
    print(
        f"device: {dev.device_kind}, jax {jax.__version__}, variant {args.variant}, dtype {cfg.dtype}, "
        f"remat {cfg.remat}, attention {cfg.attention}, text_len {args.text_len}"
    )
    if args.skip_latency and args.skip_train:
        return
    if not args.skip_train:
        print(f"{'batch':>5} {'step s':>8} {'compile s':>9} {'peak GiB':>9} {'TFLOP/s':>8} {'MFU':>6}")
        for r in bench_train(
            cfg, [int(b) for b in args.batches.split(",")], args.text_len, args.iters, args.peak_tflops
        ):
            if "error" in r:
                print(f"{r['batch']:>5} failed: {r['error']}")
                continue
            print(
                f"{r['batch']:>5} {r['step_s']:>8.3f} {r['compile_s']:>9.1f} {r['peak_gib']:>9.1f} "
                f"{r['tflops']:>8.1f} {r['mfu']:>6.1%}"
            )
    if args.skip_latency:
        return
    lat = bench_latency(cfg, args.latency_images, args.latency_prefix, max(args.iters, 10))
    print(
        f"batch-1 latency ({args.latency_images} images, {lat['prefix_tokens']} prefix tokens, bf16 params): "
        f"prefill {lat['prefill_ms']:.1f} ms, one reasoning token {lat['decode_ms']:.2f} ms, "
        f"action chunk (10 flow steps) {lat['actions_ms']:.1f} ms"
    )


if __name__ == "__main__":
    main()
