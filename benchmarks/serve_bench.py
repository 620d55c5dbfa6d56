"""Robustness and load of the policy server (`python -m sketcher_jax.serve`) on loopback, serving one
request at a time and batching requests of several connections into one model call.

    python benchmarks/serve_bench.py [--variant tiny] [--policy DIR] [--clients 8] [--requests 200]
        [--max-batch 8] [--batch-wait-ms 5] [--max-reasoning-tokens 16] [--skip-robustness]

Starts two servers as subprocesses at once (they compile side by side; the loads then run one after the
other), with `--max-batch 1` and with `--max-batch N` (random weights
of `--variant` unless --policy is given; the server runs on CPU unless $JAX_PLATFORMS says otherwise:
`JAX_PLATFORMS=cuda python benchmarks/serve_bench.py --variant small` on a GPU), and on each
  1. robustness (the batching server only): sends malformed msgpack, a text frame, a non-map, missing
     keys, wrong shapes / dtypes / state sizes, a truncated array buffer, an object dtype and an
     oversized frame; each must get an error reply *and* the same connection must then serve a valid
     request; a frame over the hard limit must close only its connection (code 1009) and the server
     must still accept new ones;
  2. load: `--clients` concurrent connections (threads) x `--requests` requests each with 64 px
     observations (the same requests for both servers); counts failures and measures requests/s,
     p50 / p90 / p99 / max latency, the mean batch size and the server's own infer / queue times.
Prints one table of both loads and the throughput ratio (batched / one at a time). Exits non-zero if any
robustness case or any load request fails.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import queue
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # on a GPU, leave its memory to the server

from sketcher_jax.serve import pack, unpack  # noqa: E402

S, STATE = 64, 13
LIMIT_MB = 1


def make_export(variant: str, path: Path) -> Path:
    """A `train.export`-style directory of `variant` with random weights (its recipe's max_len)."""
    import jax

    from configs.base import get_base_config
    from sketcher_jax import checkpoints
    from sketcher_jax.models import SketcherModel, get_model_config
    from sketcher_jax.text import Tokenizer

    model = SketcherModel(get_model_config(variant))
    checkpoints.save_export(path, model.init(jax.random.key(0)), model.config)
    (path / "assets").mkdir(exist_ok=True)
    (path / "assets" / "tokenizer.model").write_bytes(Tokenizer().serialized_model)
    max_len = get_base_config(variant).data.max_len
    (path / "assets" / "config.json").write_text(json.dumps({"data": {"max_len": max_len}}))
    return path


def launch_server(args: list[str]) -> tuple[subprocess.Popen, queue.Queue]:
    """Starts `python -m sketcher_jax.serve` (no GPU memory preallocated: the servers share the card)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.setdefault("JAX_PLATFORMS", "cpu")
    env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    cmd = [sys.executable, "-m", "sketcher_jax.serve", *args, "--port", "0", "--log-level", "ERROR"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    return proc, lines


def wait_listening(proc: subprocess.Popen, lines: queue.Queue, timeout: float = 600) -> int:
    """The port a launched server listens on, once it has compiled."""
    t_end = time.time() + timeout
    while time.time() < t_end:
        try:
            line = lines.get(timeout=1)
        except queue.Empty:
            if proc.poll() is not None:
                break
            continue
        if m := re.search(r"listening on ws://[^:]+:(\d+)", line):
            return int(m.group(1))
        print("server:", line.rstrip())
    proc.kill()
    raise SystemExit("the server did not start")


def observation(rng: np.random.Generator) -> dict:
    return {
        "observation/image": rng.integers(0, 255, (S, S, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 255, (S, S, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=STATE).astype(np.float32),
        "prompt": "stack the red block on the blue block",
    }


def robustness(port: int) -> bool:
    rng = np.random.default_rng(0)
    good = observation(rng)

    def change(**kw):
        return pack(
            {
                **{k: v for k, v in good.items() if k not in kw},
                **{k: v for k, v in kw.items() if v is not None},
            }
        )

    img = "observation/image"
    cases = [
        ("malformed msgpack", b"\xc1\xc1\xc1"),
        ("truncated msgpack", pack(good)[:-100]),
        ("text frame", "hello"),
        ("not a map", pack([1, 2, 3])),
        ("missing image key", change(**{img: None})),
        ("missing prompt", change(prompt=None)),
        ("image with 4 channels", change(**{img: np.zeros((S, S, 4), np.uint8)})),
        ("image 2-D", change(**{img: np.zeros((S, S), np.uint8)})),
        ("image int64", change(**{img: np.zeros((S, S, 3), np.int64)})),
        ("state 40 dims", change(**{"observation/state": np.zeros(40, np.float32)})),
        ("state NaN", change(**{"observation/state": np.full(STATE, np.nan, np.float32)})),
        (
            "buffer/shape mismatch",
            msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 5, b"dtype": "<f4", b"shape": [2]}),
        ),
        (
            "object dtype",
            msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}),
        ),
        ("oversized frame (2 MiB > 1 MiB)", b"\0" * (2 << 20)),
    ]
    ok_all = True
    print(f"\n{'case':34s} {'error reply':60s} then serves")
    with connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None) as ws:
        ws.recv()
        for name, frame in cases:
            ws.send(frame)
            reply = ws.recv(timeout=120)
            is_error = isinstance(reply, str) and reply.startswith("error: ")
            ws.send(pack(good))
            after = ws.recv(timeout=120)
            serves = not isinstance(after, str) and unpack(after)["actions"].shape[0] > 0
            ok_all &= is_error and serves
            text = reply if isinstance(reply, str) else "<binary reply!>"
            print(f"{name:34s} {text[:60]!s:60s} {'yes' if serves else 'NO'}")
    # Over the hard limit: the library closes that connection (1009); the server keeps accepting.
    with connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None) as ws:
        ws.recv()
        ws.send(b"\0" * (65 << 20))
        try:
            ws.recv(timeout=60)
            code = None
        except ConnectionClosed as e:
            code = e.rcvd.code if e.rcvd else None
    with connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None) as ws:
        ws.recv()
        ws.send(pack(good))
        serves = not isinstance(ws.recv(timeout=120), str)
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as r:
        health = json.loads(r.read())
    ok_all &= code == 1009 and serves and health["status"] == "ok"
    closed = f"connection closed, code {code}"
    print(f"{'frame over the hard limit (65 MiB)':34s} {closed:60s} {'yes' if serves else 'NO'}")
    print(f"health: {health}")
    return ok_all


def load(port: int, clients: int, requests: int) -> dict:
    latencies: list[list[float]] = [[] for _ in range(clients)]
    infer, queue_ms, batch_sizes, failures, modes = [], [], [], [], []
    barrier = threading.Barrier(clients + 1)

    def client(k: int):
        rng = np.random.default_rng(100 + k)
        frames = [pack(observation(rng)) for _ in range(8)]
        try:
            with connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None) as ws:
                ws.recv()
                barrier.wait()
                for i in range(requests):
                    t = time.perf_counter()
                    ws.send(frames[i % len(frames)])
                    reply = ws.recv(timeout=600)
                    latencies[k].append(time.perf_counter() - t)
                    if isinstance(reply, str):
                        failures.append(reply[:200])
                        continue
                    out = unpack(reply)
                    if out["actions"].ndim != 2 or not np.isfinite(out["actions"]).all():
                        failures.append("bad actions")
                    infer.append(out["server_timing"]["infer_ms"])
                    modes.append(out["mode"])
                    queue_ms.append(out["server_timing"]["queue_ms"])
                    batch_sizes.append(out["server_timing"]["batch_size"])
        except Exception as e:  # a dropped connection counts as a failure of every request it had left
            failures.extend([f"{type(e).__name__}: {e}"] * (requests - len(latencies[k])))
            if barrier.n_waiting:
                barrier.abort()

    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    barrier.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    lat = np.array([x for per in latencies for x in per]) * 1e3
    return {
        "clients": clients,
        "requests": int(lat.size),
        "failures": len(failures),
        "first_failures": failures[:3],
        "wall_s": wall,
        "requests_per_s": lat.size / wall,
        "latency_ms": {q: float(np.percentile(lat, p)) for q, p in (("p50", 50), ("p90", 90), ("p99", 99))}
        | {"max": float(lat.max())},
        "modes": {m: modes.count(m) for m in sorted(set(modes))},
        "mean_batch_size": statistics.mean(batch_sizes) if batch_sizes else None,
        "server_infer_ms_p50": statistics.median(infer) if infer else None,
        "server_queue_ms_p50": statistics.median(queue_ms) if queue_ms else None,
    }


def table(results: list[dict]) -> str:
    """The loads as a markdown table, then the throughput ratio of the last to the first."""
    head = "| max_batch | requests | failures | req/s | p50 ms | p90 ms | p99 ms | max ms | mean batch |"
    head += " server infer p50 ms | queue p50 ms |"
    lines = [head, "|" + "---|" * head.count(" |")]
    for r in results:
        lat = r["latency_ms"]
        cells = [r["max_batch"], r["requests"], r["failures"], f"{r['requests_per_s']:.1f}"]
        cells += [f"{lat[q]:.1f}" for q in ("p50", "p90", "p99", "max")]
        cells += [
            f"{r['mean_batch_size']:.2f}",
            f"{r['server_infer_ms_p50']:.1f}",
            f"{r['server_queue_ms_p50']:.1f}",
        ]
        lines.append("| " + " | ".join(map(str, cells)) + " |")
    ratio = results[-1]["requests_per_s"] / results[0]["requests_per_s"]
    lines.append(
        f"\nthroughput ratio (max_batch {results[-1]['max_batch']} / {results[0]['max_batch']}): {ratio:.2f}x"
    )
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variant", default="tiny", help="model size of the random-weight export (tiny, small)")
    p.add_argument("--policy", help="export dir (default: random weights of --variant)")
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--requests", type=int, default=200, help="per client")
    p.add_argument("--max-batch", type=int, default=8, help="of the batching server")
    p.add_argument("--batch-wait-ms", type=float, default=5.0, help="of the batching server")
    p.add_argument("--max-reasoning-tokens", type=int, default=16)
    p.add_argument("--skip-robustness", action="store_true")
    args = p.parse_args()
    ok, results = True, []
    with tempfile.TemporaryDirectory() as tmp:
        policy = args.policy or str(make_export(args.variant, Path(tmp) / "export"))
        server_args = ["--policy", policy, "--max-frame-mb", str(LIMIT_MB), "--action-dim", "5"]
        server_args += ["--max-reasoning-tokens", str(args.max_reasoning_tokens)]
        server_args += ["--batch-wait-ms", str(args.batch_wait_ms)]
        # both servers compile at once; the loads run one after the other once both listen
        t = time.perf_counter()
        sizes = sorted({1, args.max_batch})
        servers = {n: launch_server([*server_args, "--max-batch", str(n)]) for n in sizes}
        try:
            ports = {n: wait_listening(*servers[n]) for n in sizes}
            cpu = platform.processor() or platform.machine()
            up = time.perf_counter() - t
            print(f"servers (max_batch {sizes}) up in {up:.1f} s ({cpu}, {os.cpu_count()} cores)")
            for max_batch in sizes:
                port, proc = ports[max_batch], servers[max_batch][0]
                if max_batch == args.max_batch and not args.skip_robustness:
                    robust = robustness(port)
                    print(f"\nrobustness: {'PASS' if robust else 'FAIL'}")
                    ok &= robust
                result = load(port, args.clients, args.requests) | {"max_batch": max_batch}
                print("\nload:", json.dumps(result, indent=1))
                ok &= result["failures"] == 0 and proc.poll() is None
                results.append(result)
                proc.terminate()  # the next load runs alone
                proc.wait(30)
        finally:
            for proc, _ in servers.values():
                if proc.poll() is None:
                    proc.kill()
    print(f"\n{args.clients} clients x {args.requests} requests, variant {args.policy or args.variant}\n")
    print(table(results))
    print(f"\n{'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
