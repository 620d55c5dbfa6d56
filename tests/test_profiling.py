"""sketcher_jax.profiling: kernel categories, the per-call summary of a trace (busy time as the union
of kernel intervals, nested CPU thunks counted once), a real `jax.profiler` trace read back, and the speed
suite picking the summaries out of a row's log."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import speed_suite  # noqa: E402

from sketcher_jax import profiling as ts  # noqa: E402


@pytest.mark.parametrize(
    "kernel, want",
    [
        ("cudnn_generated_fort_native_sdpa_sm90_flash_fprop_wgmma_f16", "attention"),
        ("sm90_xmma_gemm_bf16bf16_bf16f32_f32_tn_n_tilesize128x256x64", "matmul"),
        ("nvjet_tst_256x128_64x4_2x1_v_bz_coopA_TNT", "matmul"),
        ("ncclDevKernel_AllReduce_Sum_f32_RING_LL", "collective"),
        ("input_transpose_fusion_3", "copy / layout"),
        ("loop_multiply_fusion_12", "fusion / elementwise"),
        ("while.1", "other"),
    ],
)
def test_kernel_categories(kernel, want):
    assert ts.category(kernel) == want


def test_summary_counts_overlap_once_and_reports_idle():
    ms = 1e6  # ns
    events = [("gemm_a", 0, 4 * ms), ("loop_add_fusion", 2 * ms, 6 * ms), ("gemm_a", 10 * ms, 12 * ms)]
    s = ts.summarize(events, calls=2, wall_s=0.016)
    assert s["wall_ms"] == pytest.approx(8.0) and s["busy_ms"] == pytest.approx(4.0)  # 8 ms busy / 2 calls
    assert s["idle_share"] == pytest.approx(0.5) and s["kernels_per_call"] == 1.5
    assert s["categories"]["matmul"]["ms"] == pytest.approx(3.0)  # kernel time may overlap: 6 of 10 ms
    assert s["categories"]["matmul"]["share"] == pytest.approx(0.6)
    assert [t["name"] for t in s["top"]] == ["gemm_a", "loop_add_fusion"] and s["top"][0]["count"] == 1.0


def test_an_empty_trace_says_so():
    s = ts.summarize([], calls=1, wall_s=0.01)
    assert s["busy_ms"] == 0 and s["idle_share"] == 1.0 and s["categories"] == {}
    assert "no kernels in the trace" in ts.format_summary(s, "x")


def test_enclosing_thunks_are_dropped():
    events = [("while.1", 0, 10), ("dot.2", 1, 4), ("fusion.3", 5, 9), ("copy.4", 12, 13)]
    assert [e[0] for e in ts._leaves(events)] == ["dot.2", "fusion.3", "copy.4"]


def test_a_real_trace_is_read_back(tmp_path):
    f = jax.jit(lambda a: jnp.tanh(a @ a).sum())
    a = jnp.ones((128, 128))
    f(a).block_until_ready()
    s = ts.trace_calls(f, (a,), iters=2, logdir=str(tmp_path))
    assert s["calls"] == 2 and s["kernels_per_call"] > 0 and 0 < s["busy_ms"] <= s["wall_ms"]
    assert abs(sum(c["share"] for c in s["categories"].values()) - 1.0) < 1e-6
    text = ts.format_summary(s, "tanh of a matmul")
    assert text.startswith("profile tanh of a matmul: ")
    log = "timing table\n" + text + "\nwrote table\n"
    assert speed_suite.profiles(log) == [text]


def test_the_suite_reads_the_agent_bench_with_int8_weights():
    """agent_bench's `--quantize int8` line (tiny, on this CPU) becomes the suite's two int8 rows."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "benchmarks/agent_bench.py", "--variant", "tiny", "--batches", "1"]
    cmd += ["--reason-tokens", "8", "--iters", "1", "--quantize", "int8"]
    out = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    parsed = speed_suite.parse_agent(out.stdout)
    q = parsed["int8"]
    assert q is not None and q["total"] == 8 and 0 <= q["same"] <= 8 and q["token_ms"] > 0
    run = dict(timed_out=False, rc=0, wall_s=1.0, log="agent.log", command="agent_bench")
    s = dict(variant="tiny", agent_batches=(1, 1))
    rows = {r["name"]: r for r in speed_suite.rows_agent(parsed, run, s)}
    decode = rows["reasoning decode, tiny, batch 1, int8 weights: ms per token step"]
    assert decode["value"] == q["token_ms"] and decode["status"] in ("met", "not met")
    assert "200-token sketch, tiny, batch 1, int8 weights" in rows
