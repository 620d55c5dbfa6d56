"""The real stage-3 training step (train/step.py) on one device: sketch perturbation + rendering +
loss + the configured optimiser (per-group AdamW via multi_transform, frozen groups, clipping,
MultiSteps accumulation), jitted with the state donated, as train.main runs it.

    python benchmarks/train_bench.py [--variant pi0] [--micro 8,16,32] [--global-batch 32] [--iters 4]
                                     [--profile DIR]

For each micro-batch m, accumulation = global / m; prints micro-step time, the time of one optimiser
update (= accumulation micro-steps), peak device memory, update steps/s and MFU (model FLOPs, remat
recomputation not counted, against `--peak-tflops`, 989 = H100 SXM dense bf16). Random weights and a
synthetic half-reasoning / half-action batch whose total length is the config's `data.max_len`.
`--profile DIR` traces `--iters` micro-steps of the first micro size and prints where their time goes
(`sketcher_jax.profiling`: kernel categories, device idle share, heaviest kernels).
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from agent_bench import SKETCH  # benchmarks/ is on sys.path when run as a script
from model_bench import make_batch

from configs import stage3
from sketcher_jax.data.samples import SKETCH_FIELDS, SKETCH_PREFIX
from sketcher_jax.models import SketcherModel, get_model_config
from sketcher_jax.models.flops import train_flops_per_sample
from sketcher_jax.profiling import format_summary, trace_calls
from sketcher_jax.sketch import to_arrays
from train.optimizer import make_optimizer
from train.step import StepConfig, TrainState, make_train_step


def raw_batch(model: SketcherModel, batch: int, text_len: int) -> dict:
    """A pipeline-style raw batch (u8 images, sketch arrays) around model_bench's token layout."""
    b = make_batch(model, batch, text_len, prefix=text_len // 4)
    S = model.config.vision.image_size
    rng = np.random.default_rng(0)
    arrays = to_arrays(SKETCH, width=S, height=S)
    raw = {
        "images": rng.integers(0, 255, (batch, 3, S, S, 3), dtype=np.uint8),
        "image_mask": np.ones((batch, 3), bool),
        "sketch_valid": np.ones(batch, bool),
        "tokens": b.obs.tokens,
        "input_mask": b.obs.input_mask,
        "ar_mask": b.obs.ar_mask,
        "loss_mask": b.loss_mask,
        "state": b.obs.state,
        "actions": b.actions,
        "action_mask": b.action_mask,
    }
    for f in SKETCH_FIELDS:
        raw[SKETCH_PREFIX + f] = np.broadcast_to(
            np.asarray(getattr(arrays, f)), (batch, *np.shape(getattr(arrays, f)))
        )
    return jax.device_put(raw)


def profile_step(compiled, state, raw: dict, iters: int, logdir: str, title: str):
    """Trace `iters` micro-steps of the compiled (state-donating) step -> (state after them, summary)."""
    held = [state]

    def one_step():
        held[0], metrics = compiled(held[0], raw, jax.random.key(2))
        return metrics

    summary = format_summary(trace_calls(one_step, (), iters, logdir), title)
    return held[0], summary


def bench(
    variant: str,
    micros: list[int],
    global_batch: int,
    text_len: int,
    iters: int,
    peak: float,
    profile: str | None = None,
):
    rows = []
    for m in micros:
        cfg = stage3.get_config(variant)
        base = get_model_config(variant)
        text_len = text_len or cfg.data.max_len - base.image_tokens - 1 - base.action_horizon
        cfg.grad_accumulation = max(1, global_batch // m)
        mc = cfg.model
        mcfg = get_model_config(variant).replace(
            dtype=mc.dtype, param_dtype=mc.param_dtype, remat=mc.remat, attention=mc.attention
        )
        model = SketcherModel(mcfg)
        tx, _ = make_optimizer(cfg, total_steps=1000)
        step = jax.jit(
            make_train_step(model, tx, StepConfig(frozen=tuple(cfg.optimizer.frozen))), donate_argnums=0
        )
        params = jax.jit(model.init)(jax.random.key(0))
        state = TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=jax.jit(tx.init)(params))
        raw = raw_batch(model, m, text_len)
        try:
            t0 = time.perf_counter()
            compiled = step.lower(state, raw, jax.random.key(1)).compile()
            compile_s = time.perf_counter() - t0
            state, metrics = compiled(state, raw, jax.random.key(1))
            jax.block_until_ready(metrics)
            times = []
            for _ in range(iters * cfg.grad_accumulation):
                t0 = time.perf_counter()
                state, metrics = compiled(state, raw, jax.random.key(2))
                jax.block_until_ready(metrics)
                times.append(time.perf_counter() - t0)
        except Exception as e:  # RESOURCE_EXHAUSTED and the like: report, go on
            rows.append(dict(micro=m, error=f"{type(e).__name__}: {str(e)[:160]}"))
            del state, params
            continue
        summary = None
        if profile and m == micros[0]:  # where the micro-step's time goes (sketcher_jax.profiling)
            state, summary = profile_step(
                compiled, state, raw, iters, f"{profile}/micro{m}", f"{variant} micro-step, micro {m}"
            )
        micro_s = statistics.median(times)
        update_s = micro_s * cfg.grad_accumulation
        flops = train_flops_per_sample(mcfg, text_len) * m
        stats = jax.devices()[0].memory_stats() or {}
        rows.append(
            dict(
                micro=m,
                accum=cfg.grad_accumulation,
                micro_s=micro_s,
                update_s=update_s,
                updates_per_s=1.0 / update_s,
                compile_s=compile_s,
                peak_gib=stats.get("peak_bytes_in_use", 0) / 2**30,
                mfu=flops / micro_s / (peak * 1e12),
                loss=float(metrics["loss"]),
                profile=summary,
            )
        )
        del state, params, compiled
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="pi0")
    ap.add_argument("--micro", default="8,16,32")
    ap.add_argument("--global-batch", type=int, default=32)
    ap.add_argument("--text-len", type=int, default=0, help="0: the config's (data.max_len - images - 1 - H)")
    ap.add_argument("--iters", type=int, default=4)
    ap.add_argument("--peak-tflops", type=float, default=989.0)
    ap.add_argument(
        "--profile", default=None, help="trace the first micro size's step into this dir, print a summary"
    )
    a = ap.parse_args()
    dev = jax.devices()[0]
    print(
        f"device: {dev.device_kind}, jax {jax.__version__}, variant {a.variant}, "
        f"global batch {a.global_batch}"
    )
    print(f"{'micro':>5} {'accum':>5} {'micro s':>8} {'update s':>8} {'upd/s':>6} {'peak GiB':>8} {'MFU':>6}")
    rows = bench(
        a.variant,
        [int(x) for x in a.micro.split(",")],
        a.global_batch,
        a.text_len,
        a.iters,
        a.peak_tflops,
        a.profile,
    )
    for r in rows:
        if "error" in r:
            print(f"{r['micro']:>5} failed: {r['error']}")
            continue
        print(
            f"{r['micro']:>5} {r['accum']:>5} {r['micro_s']:>8.3f} {r['update_s']:>8.3f} "
            f"{r['updates_per_s']:>6.2f} {r['peak_gib']:>8.1f} {r['mfu']:>6.1%}"
        )

    for r in rows:
        if r.get("profile"):
            print(r["profile"])


if __name__ == "__main__":
    main()
