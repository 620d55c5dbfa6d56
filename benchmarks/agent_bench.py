"""Per-decision latency of the See-Think-Sketch-Act agent: the jitted calls `SketchAgent` makes.

    python benchmarks/agent_bench.py [--variant pi0] [--batches 1,64] [--reason-tokens 192] [--iters 5]
                                     [--compare-scan] [--quantize int8] [--profile DIR]

For each batch size: `decide` (sketch rendering onto the reference view + prefill over 3 images and
the prompt + gate + the gate's decode step), `reason` (KV-cached greedy decode of the reasoning, all
rows active; random weights rarely emit <EOR>, so it runs the full `--reason-tokens`) and `act` (an
action chunk, 10 flow steps on the cache). Prints ms per call, reasoning tokens/s and the time to
produce one sketch (decide + reason of `--reason-tokens` tokens). bf16 parameters, random weights.
The policy runs its layers unrolled (`Policy(unroll_layers=True)`, the default); `--compare-scan` first
times the same calls at the first batch size with the layers under `nn.scan`, as before issue 15.
`--quantize int8` also times them at the first batch size with int8 weight-only trunk matrices
(`Policy(quantize="int8")`) and counts how many greedy reasoning tokens equal the bf16 policy's (random
weights give near-uniform logits, so this agreement is a lower bound on a trained model's).
`--profile DIR` traces `decide`, `reason` and `act` at the first batch size and prints where their time
goes (`sketcher_jax.profiling`).
"""

from __future__ import annotations

import argparse

import jax
import numpy as np
from model_bench import _time  # benchmarks/ is on sys.path when run as a script

from sketcher_jax.agent import Policy
from sketcher_jax.models import SketcherModel, get_model_config
from sketcher_jax.profiling import format_summary, trace_calls
from sketcher_jax.sketch import Sketch
from sketcher_jax.text import Tokenizer

SKETCH = Sketch(
    boxes=((40, 60, 90, 110),), points=((65, 85),), star_points=((150, 120),), arrows=((65, 85, 150, 120),)
)


def synthetic_batch(policy: Policy, batch: int, prompt_tokens: int, seed: int = 0) -> dict:
    """An agent batch with random images, a sketch on every row and a random prompt of the given length."""
    rng = np.random.default_rng(seed)
    S, L, c = policy.image_size, policy.text_len, policy.model.config
    img = rng.integers(0, 255, (batch, S, S, 3), dtype=np.uint8)
    tokens = np.zeros(L, np.int32)
    tokens[:prompt_tokens] = rng.integers(7, min(c.vocab_size, 250_000), prompt_tokens)
    prompt = {"tokens": tokens, "input_mask": np.arange(L) < prompt_tokens, "ar_mask": np.zeros(L, bool)}
    sk = policy.sketch_fields(SKETCH, S, S)
    return policy.batch(
        img, img, img, np.ones(batch, bool), [sk] * batch, [prompt] * batch, np.zeros((batch, 13), np.float32)
    )


def bench(
    variant: str,
    batches: list[int],
    reason_tokens: int,
    prompt_tokens: int,
    iters: int,
    unroll: bool = True,
    profile: str | None = None,
    quantize: str | None = None,
) -> list[dict]:
    cfg = get_model_config(variant).replace(param_dtype="bfloat16")
    model = SketcherModel(cfg)
    max_len = cfg.image_tokens + prompt_tokens + reason_tokens + 2 + 1 + cfg.action_horizon
    policy = Policy(
        model,
        jax.jit(model.init)(jax.random.key(0)),
        Tokenizer(),
        max_len=max_len,
        max_reasoning_tokens=reason_tokens,
        unroll_layers=unroll,
        quantize=quantize,
    )
    params = policy.params
    rows = []
    for b in batches:
        batch = synthetic_batch(policy, b, prompt_tokens)
        force = np.zeros(b, bool)
        active = np.ones(b, bool)
        temp = np.zeros(b, np.float32)
        cache, logits, _, state = policy.decide(params, batch, force)
        key = jax.random.key(1)
        decide_s = _time(policy.decide, params, batch, force, iters=iters)
        reason_s = _time(policy.reason, params, cache, logits, key, active, temp, iters=iters)
        _, lengths = policy.reason(params, cache, logits, key, active, temp)
        act_s = _time(policy.act, params, cache, state, key, iters=iters)
        n = int(np.max(np.asarray(lengths)))
        profiles = []
        if profile and b == batches[0]:
            calls = (
                ("decide", policy.decide, (params, batch, force)),
                (f"reason ({n} tokens)", policy.reason, (params, cache, logits, key, active, temp)),
                ("act", policy.act, (params, cache, state, key)),
            )
            for name, fn, args in calls:
                summary = trace_calls(fn, args, iters, f"{profile}/{name.split()[0]}")
                profiles.append(format_summary(summary, f"{variant} {name}, batch {b}"))
        rows.append(
            dict(
                batch=b,
                prefix_tokens=cfg.image_tokens + prompt_tokens,
                decide_ms=1e3 * decide_s,
                reason_ms=1e3 * reason_s,
                tokens=n,
                token_ms=1e3 * reason_s / max(n, 1),
                tokens_per_s=b * n / reason_s,
                sketch_s=decide_s + reason_s,
                act_ms=1e3 * act_s,
                greedy=np.asarray(policy.reason(params, cache, logits, key, active, temp)[0]),
                peak_gib=(jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use", 0) / 2**30,
                profiles=profiles,
            )
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="pi0")
    ap.add_argument("--batches", default="1,64")
    ap.add_argument("--reason-tokens", type=int, default=192)
    ap.add_argument("--prompt-tokens", type=int, default=48)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--compare-scan", action="store_true", help="also time the scanned layers (first batch)")
    ap.add_argument("--quantize", choices=("int8",), help="also time int8 weight-only trunk (first batch)")
    ap.add_argument(
        "--profile", default=None, help="trace the first batch's calls into this dir, print summaries"
    )
    a = ap.parse_args()
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind}, jax {jax.__version__}, variant {a.variant} (bf16 params)")
    batches = [int(x) for x in a.batches.split(",")]
    if a.compare_scan:
        (r,) = bench(a.variant, batches[:1], a.reason_tokens, a.prompt_tokens, a.iters, unroll=False)
        print(
            f"layers under nn.scan, batch {r['batch']}: decide {r['decide_ms']:.1f} ms, "
            f"{r['token_ms']:.2f} ms/token, act {r['act_ms']:.1f} ms"
        )
    rows = bench(a.variant, batches, a.reason_tokens, a.prompt_tokens, a.iters, profile=a.profile)
    if a.quantize:
        (r,) = bench(a.variant, batches[:1], a.reason_tokens, a.prompt_tokens, a.iters, quantize=a.quantize)
        ref, got = rows[0]["greedy"], r["greedy"]
        same = int((ref == got).sum())
        prefix = int(np.argmin(np.append((ref == got).all(axis=0), False)))  # tokens equal in every row
        print(
            f"{a.quantize} weights, batch {r['batch']}: decide {r['decide_ms']:.1f} ms, "
            f"{r['token_ms']:.2f} ms/token, act {r['act_ms']:.1f} ms; greedy tokens equal to bf16: "
            f"{same} of {ref.size}, identical prefix {prefix}"
        )
    print("layers unrolled (the policy's default):")
    print(
        f"{'batch':>5} {'prefix':>6} {'decide ms':>9} {'reason ms':>9} {'tokens':>6} {'ms/token':>8} "
        f"{'tokens/s':>9} {'s/sketch':>8} {'act ms':>7} {'peak GiB':>8}"
    )
    for r in rows:
        print(
            f"{r['batch']:>5} {r['prefix_tokens']:>6} {r['decide_ms']:>9.1f} {r['reason_ms']:>9.1f} "
            f"{r['tokens']:>6} {r['token_ms']:>8.2f} {r['tokens_per_s']:>9.0f} {r['sketch_s']:>8.2f} "
            f"{r['act_ms']:>7.1f} {r['peak_gib']:>8.1f}"
        )

    for text in (p for r in rows for p in r["profiles"]):
        print(text)


if __name__ == "__main__":
    main()
