"""Where a jitted call's time goes: a `jax.profiler` trace of a few calls, summarised per kernel category.

    from sketcher_jax.profiling import trace_calls, format_summary
    summary = trace_calls(step, (state, batch, key), iters=3, logdir="/tmp/trace")
    print(format_summary(summary, "pi0 stage-3 update"))

The trace is read back with `jax.profiler.ProfileData` (no TensorBoard or xprof needed). On a GPU the
kernels are the events of the device planes' stream lines; on the CPU, the XLA thunks (events with an
`hlo_op` stat; enclosing ones such as a scan's `while` are dropped, so nothing is counted twice). Each
kernel is put in a category by its name (`category`), and the summary reports, per call: wall time,
device-busy time (the union of the kernels' intervals), idle share (launch gaps and host work), time per
category and the heaviest kernels. Used by `train_bench.py --profile` and `agent_bench.py --profile`,
`mjx_envs.bench --profile`, hence by the speed suite's rows (issue 15: a profile next to every result).
"""

from __future__ import annotations

import glob
import os
import re
import time
from collections import defaultdict

import jax

# First match wins: attention kernels (cuDNN flash) before plain GEMMs, collectives before copies. On the
# CPU, `ynn_fusion` thunks are YNNPACK matmuls (with their fused elementwise ops).
CATEGORIES = (
    ("attention", r"fmha|flash|sdpa|attention"),
    ("matmul", r"gemm|ynn|nvjet|cublas|cutlass|xmma|wgmma|matmul|\bdot\b|dot[._]|convolution"),
    ("collective", r"nccl|all-reduce|all-gather|reduce-scatter|all-to-all|collective|send|recv"),
    ("copy / layout", r"memcpy|memset|copy|transpose|dynamic-(update-)?slice|concatenate|pad|gather|scatter"),
    (
        "fusion / elementwise",
        r"fusion|reduce|elementwise|loop|convert|broadcast|select|add|multiply|exp|tanh",
    ),
)
_PATTERNS = tuple((name, re.compile(p, re.IGNORECASE)) for name, p in CATEGORIES)


def category(kernel: str) -> str:
    """The category of a kernel or HLO op name ("other" when nothing matches)."""
    for name, pattern in _PATTERNS:
        if pattern.search(kernel):
            return name
    return "other"


def _leaves(events: list[tuple[str, float, float]]) -> list[tuple[str, float, float]]:
    """(name, start, end) events of one line without those that enclose the next one (nested thunks)."""
    events = sorted(events, key=lambda e: (e[1], -e[2]))
    return [e for e, nxt in zip(events, events[1:] + [None]) if nxt is None or nxt[1] >= e[2]]


def kernel_events(path: str) -> list[tuple[str, float, float]]:
    """(name, start_ns, end_ns) of every device kernel in an .xplane.pb (CPU: every leaf XLA thunk)."""
    from jax.profiler import ProfileData

    data = ProfileData.from_file(path)
    out = []
    devices = [p for p in data.planes if p.name.startswith("/device:")]
    for plane in devices:  # GPU: the kernels of the stream lines; else (TPU) the "XLA Ops" line
        lines = list(plane.lines)
        kept = [x for x in lines if x.name.startswith("Stream")] or [x for x in lines if x.name == "XLA Ops"]
        for line in kept:
            out += [(e.name, e.start_ns, e.end_ns) for e in line.events if e.duration_ns > 0]
    if devices:  # an accelerator's trace: only its kernels count (host thunks there are launches)
        return out
    for plane in data.planes:  # CPU backend: thunks on the host's XLA threads
        if plane.name != "/host:CPU":
            continue
        for line in plane.lines:
            ev = [
                (e.name, e.start_ns, e.end_ns)
                for e in line.events
                if e.duration_ns > 0 and any(k == "hlo_op" for k, _ in e.stats)
            ]
            out += _leaves(ev)
    return out


def summarize(events: list[tuple[str, float, float]], calls: int, wall_s: float, top: int = 8) -> dict:
    """Per-call totals of `events` traced over `calls` calls that took `wall_s` seconds in all."""
    busy, end = 0.0, -1.0
    for _, s, e in sorted(events, key=lambda x: x[1]):  # union of the intervals
        if e > end:
            busy += e - max(s, end)
            end = e
    by_cat, by_name, count = defaultdict(float), defaultdict(float), defaultdict(int)
    for name, s, e in events:
        by_cat[category(name)] += e - s
        by_name[name] += e - s
        count[name] += 1
    kernel_ns = sum(by_cat.values())
    wall_ms = 1e3 * wall_s / calls
    busy_ms = busy / 1e6 / calls
    return dict(
        calls=calls,
        wall_ms=wall_ms,
        busy_ms=busy_ms,
        idle_share=max(0.0, 1.0 - busy_ms / wall_ms) if wall_ms > 0 else 0.0,
        kernels_per_call=len(events) / calls,
        categories={
            k: dict(ms=v / 1e6 / calls, share=v / kernel_ns)
            for k, v in sorted(by_cat.items(), key=lambda kv: -kv[1])
        },
        top=[
            dict(name=k, ms=v / 1e6 / calls, count=count[k] / calls)
            for k, v in sorted(by_name.items(), key=lambda kv: -kv[1])[:top]
        ],
    )


def trace_calls(fn, args: tuple, iters: int, logdir: str) -> dict:
    """Trace `iters` calls of fn(*args) (already compiled and warm) and summarise them."""
    os.makedirs(logdir, exist_ok=True)
    before = set(glob.glob(f"{logdir}/**/*.xplane.pb", recursive=True))
    with jax.profiler.trace(logdir):
        t0 = time.perf_counter()
        for _ in range(iters):
            jax.block_until_ready(fn(*args))
        wall = time.perf_counter() - t0
    (path,) = set(glob.glob(f"{logdir}/**/*.xplane.pb", recursive=True)) - before
    return summarize(kernel_events(path), iters, wall) | dict(trace=path)


def format_summary(s: dict, title: str) -> str:
    """A few lines: `profile <title>:` then wall / busy / idle, the categories and the heaviest kernels."""
    lines = [
        f"profile {title}: {s['wall_ms']:.2f} ms per call, device busy {s['busy_ms']:.2f} ms "
        f"(idle {s['idle_share']:.0%}), {s['kernels_per_call']:.0f} kernels per call",
        "  " + ", ".join(f"{k} {v['ms']:.2f} ms ({v['share']:.0%})" for k, v in s["categories"].items()),
    ]
    if not s["top"]:
        lines[1] = "  no kernels in the trace (on a GPU: is CUPTI available to the profiler?)"
    lines += [f"  {t['ms']:8.3f} ms  x{t['count']:<5.0f} {t['name'][:90]}" for t in s["top"]]
    return "\n".join(lines)
