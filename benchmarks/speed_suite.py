"""The speed targets of issue 15 in one device call: each existing benchmark as a subprocess with its own
time budget, its output parsed into one markdown table (measured value, target, met / not met / failed,
device, jax version, date and the command of every row).

    source .whl/setup.sh && JAX_PLATFORMS=cuda python benchmarks/speed_suite.py --out $OUT/speed   (GPU)
    JAX_PLATFORMS=cpu python benchmarks/speed_suite.py --smoke --out /tmp/speed                     (CPU)

Rows (GPU sizes; `--smoke` runs the same scripts on the `tiny` model, a few envs and a few iterations, and
the row names say so):
  train  benchmarks/train_bench.py: pi0 stage-3 update, global batch 32 on one GPU: MFU          >= 45 %
  agent  benchmarks/agent_bench.py: pi0 reasoning decode ms/token at batch 1 (<= 2.5) and 64 (<= 6),
         a 200-token sketch at batch 1 (<= 0.5 s), an action chunk (H = 50, 10 flow steps) at batch 1
         (<= 20 ms); the GPU run also times the layers under `nn.scan` at batch 1 (`--compare-scan`, the
         layout before the policy unrolled them), noted beside the unrolled numbers
  serve  benchmarks/serve_bench.py: `small` policy server, 8 concurrent clients, batched / one-at-a-time
         throughput (>= 4x) and the p99 latency
  mjx    python -m mjx_envs.bench on tidy_table at 1k / 4k / 16k envs: physics steps/s (>= 1M at >= 4k
         envs) and rendered frames/s, ego + wrist at 224x224 (>= 30k at >= 1k envs)
The rows run one after another; a row's timeout is its share (`WEIGHTS`) of the budget still left, so time
a row does not use goes to the next ones, and a row that fails or runs out of time loses only itself (what
it printed before is still parsed: the MJX bench prints one line per env count). The whole stays inside
`--budget-s` (default 530 s, under 9 minutes with start-up). Writes <out>/<row>.log (each subprocess's
stdout + stderr), <out>/table.md and <out>/results.json, and prints the table. The train, agent and mjx
rows also trace their calls (`--profile`, traces under /tmp, `sketcher_jax.profiling`); the summaries of
where the time goes follow the table under "Profiles".
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # for sketcher_jax's model configs (imported without starting a backend)
ORDER = ("train", "agent", "serve", "mjx")  # MJX last: it is the likeliest to run long and prints as it goes
# shares of the budget, in seconds at 530. The H100 run of 2026-12-21 needed train 81 s, agent 82 s (scanned
# layers; unrolled ones compile about 2.5x longer on the CPU), serve more than its 101 s (two servers warming
# up, the batching one for 4 batch sizes), mjx more than 132 s (one compile per env count)
PROFILES = "/tmp/speed_suite_traces"  # raw traces stay on the machine (too large to bring back)
WEIGHTS = {"train": 95, "agent": 150, "serve": 140, "mjx": 145}


# Per-row settings: (field, GPU run, CPU smoke run); --train-micro / --mjx-envs override micro / envs.
SIZES = (
    ("variant", "pi0", "tiny"),
    ("micro", "32", "4"),
    ("global_batch", 32, 4),
    ("train_iters", 3, 1),
    ("agent_batches", (1, 64), (1, 8)),
    ("agent_iters", 3, 2),
    ("serve_variant", "small", "tiny"),
    ("serve_requests", 100, 5),
    ("envs", "1024,4096,16384", "8,16"),
    ("steps", 10, 5),
    ("chunk", 1024, 8),
)


def sizes(smoke: bool, args: argparse.Namespace) -> dict:
    """Per-row settings of the GPU run or the CPU smoke run."""
    s = {field: small if smoke else full for field, full, small in SIZES}
    s["micro"] = args.train_micro or s["micro"]
    s["envs"] = args.mjx_envs or s["envs"]
    return s


def commands(s: dict, args: argparse.Namespace) -> dict[str, tuple[list[str], dict[str, str]]]:
    """Row -> (argv after `python`, extra environment)."""
    batches = ",".join(map(str, s["agent_batches"]))
    # pi0 at micro 32 peaks at ~63 GiB: over the default 75 % preallocated of an 80 GB card
    frac = os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.95")
    train_env = {} if args.smoke else {"XLA_PYTHON_CLIENT_MEM_FRACTION": frac}
    return {
        "train": (
            [
                "benchmarks/train_bench.py",
                *("--variant", s["variant"], "--micro", s["micro"], "--global-batch", str(s["global_batch"])),
                *("--iters", str(s["train_iters"]), "--peak-tflops", str(args.peak_tflops)),
                *("--profile", f"{PROFILES}/train"),
            ],
            train_env,
        ),
        "agent": (
            [
                "benchmarks/agent_bench.py",
                *("--variant", s["variant"], "--batches", batches, "--reason-tokens", "200"),
                *("--iters", str(s["agent_iters"]), "--profile", f"{PROFILES}/agent"),
                *(() if args.smoke else ("--compare-scan",)),
                *("--quantize", "int8"),
            ],
            {},
        ),
        "serve": (
            [
                "benchmarks/serve_bench.py",
                *("--variant", s["serve_variant"], "--clients", "8", "--requests", str(s["serve_requests"])),
                "--skip-robustness",
            ],
            {},
        ),
        "mjx": (
            [
                *("-m", "mjx_envs.bench", "--task", "tidy_table", "--envs", s["envs"]),
                *("--steps", str(s["steps"]), "--chunk", str(s["chunk"]), "--profile", f"{PROFILES}/mjx"),
            ],
            {},
        ),
    }


# ----------------------------------------------------------------------------------------------- running


def run_row(argv: list[str], extra_env: dict, log_path: Path, timeout: float) -> dict:
    """Run `python argv` from the checkout's root, stdout + stderr into log_path; at the timeout, interrupt
    and then kill its process group (the serve bench's servers included)."""
    env = {**os.environ, **extra_env, "PYTHONUNBUFFERED": "1"}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    env.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    t0 = time.monotonic()
    with open(log_path, "w") as log:
        log.write(f"$ {display_command(argv, extra_env)}\n")
        log.flush()
        proc = subprocess.Popen(
            [sys.executable, *argv],
            cwd=ROOT,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        timed_out = False
        try:
            proc.wait(timeout=max(timeout, 1))
        except subprocess.TimeoutExpired:  # SIGINT first: the serve bench then stops its server, cleans up
            timed_out = True
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
                _kill_group(proc, sig)
                try:
                    proc.wait(timeout=5)
                    break
                except subprocess.TimeoutExpired:
                    pass
            proc.wait()
        _kill_group(proc, signal.SIGKILL)  # anything of the row's group still alive (a server it started)
    return dict(rc=proc.returncode, timed_out=timed_out, wall_s=time.monotonic() - t0, timeout_s=timeout)


def _kill_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)  # the row's own session (start_new_session): its pgid is its pid
    except (ProcessLookupError, PermissionError):
        pass


def display_command(argv: list[str], extra_env: dict) -> str:
    prefix = " ".join(f"{k}={v}" for k, v in extra_env.items())
    return (prefix + " " if prefix else "") + shlex.join(["python", *argv])


def probe() -> dict:
    """Device kind, platform and jax version from a short subprocess (this process never starts a backend,
    so that the rows get the whole card)."""
    code = (
        "import json, jax; d = jax.devices()[0]; "
        "print(json.dumps(dict(device=d.device_kind, platform=d.platform, jax=jax.__version__, "
        "n=jax.device_count())))"
    )
    env = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false", "TF_CPP_MIN_LOG_LEVEL": "2"}
    try:
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env, cwd=ROOT
        )
        return json.loads(out.stdout.strip().splitlines()[-1])
    except Exception as e:  # the rows still run; the table says the device is unknown
        from importlib.metadata import version

        return dict(device=f"unknown ({type(e).__name__})", platform="?", jax=version("jax"), n=0)


# ----------------------------------------------------------------------------------------------- parsing

NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|nan|inf"


def _numeric_rows(text: str, header: str, ncols: int) -> list[list[float]]:
    """Lines after the line containing `header` made of exactly ncols numbers (an optional % at the end)."""
    rows, seen = [], False
    for line in text.splitlines():
        if header in line:
            seen = True
            continue
        if not seen:
            continue
        toks = line.replace("%", " ").split()
        if len(toks) == ncols and all(re.fullmatch(NUM, t) for t in toks):
            rows.append([float(t) for t in toks])
    return rows


def parse_train(text: str) -> dict:
    keys = ("micro", "accum", "micro_s", "update_s", "updates_per_s", "peak_gib", "mfu_pct")
    rows = [dict(zip(keys, r)) for r in _numeric_rows(text, "micro accum", len(keys))]
    errors = re.findall(r"^\s*(\d+) failed: (.*)$", text, re.M)
    return dict(rows=rows, errors=[dict(micro=int(m), error=e) for m, e in errors])


def parse_agent(text: str) -> dict:
    keys = ("batch", "prefix", "decide_ms", "reason_ms", "tokens", "token_ms", "tokens_per_s", "sketch_s")
    keys += ("act_ms", "peak_gib")
    scan = re.search(rf"under nn.scan, batch \d+: decide ({NUM}) ms, ({NUM}) ms/token, act ({NUM}) ms", text)
    int8 = re.search(
        rf"int8 weights, batch \d+: decide ({NUM}) ms, ({NUM}) ms/token, act ({NUM}) ms; greedy tokens "
        rf"equal to bf16: (\d+) of (\d+), identical prefix (\d+)",
        text,
    )
    int8_keys = ("decide_ms", "token_ms", "act_ms", "same", "total", "prefix")
    return dict(
        rows=[dict(zip(keys, r)) for r in _numeric_rows(text, "decide ms", len(keys))],
        scan=scan and dict(zip(("decide_ms", "token_ms", "act_ms"), map(float, scan.groups()))),
        int8=int8 and dict(zip(int8_keys, map(float, int8.groups()))),
    )


def parse_mjx(text: str) -> dict:
    keys = ("envs", "steps_per_s", "frames_per_s", "images_per_s", "ms_per_frame")
    rows = [dict(zip(keys, r)) for r in _numeric_rows(text, "physics steps/s", len(keys))]
    for n, sps in re.findall(rf"^\s*(\d+) failed after physics ({NUM}) steps/s", text, re.M):
        rows.append(dict(envs=float(n), steps_per_s=float(sps), frames_per_s=float("nan")))
    return dict(rows=sorted(rows, key=lambda r: r["envs"]))


def parse_serve(text: str) -> dict:
    """The `load: {...}` JSON blocks the serve bench prints, one per server, keyed by max_batch."""
    loads, dec = {}, json.JSONDecoder()
    for m in re.finditer(r"^load: ", text, re.M):
        try:
            obj, _ = dec.raw_decode(text, m.end())
        except json.JSONDecodeError:
            continue
        loads[int(obj["max_batch"])] = obj
    return dict(loads=loads, passed=bool(re.search(r"^PASS$", text, re.M)))


PARSERS = {"train": parse_train, "agent": parse_agent, "serve": parse_serve, "mjx": parse_mjx}


# ------------------------------------------------------------------------------------------ table rows


def at_least(limit):
    return lambda v: v >= limit


def _row(name, value, shown, target, ok, run, note=""):
    """One table line: status met / not met from `ok(value)`, failed when there is no value."""
    if value is None:
        status = "failed"
        why = "timed out" if run["timed_out"] else f"exit {run['rc']}"
        shown = f"no number ({why} after {run['wall_s']:.0f} s; see {run['log']})"
        shown += f": {note}" if note else ""
        note = ""
    else:
        status = "reported" if ok is None else "met" if ok(value) else "not met"
        if run["timed_out"]:
            note = (note + "; " if note else "") + f"row timed out after {run['wall_s']:.0f} s"
        elif run["rc"]:
            note = (note + "; " if note else "") + f"exit {run['rc']}"
    return dict(
        name=name,
        value=value,
        measured=shown + (f" ({note})" if note else ""),
        target=target,
        status=status,
        command=run["command"],
        log=run["log"],
    )


def rows_train(p: dict, run: dict, s: dict) -> list[dict]:
    name = f"{s['variant']} stage-3 training update, global batch {s['global_batch']}, 1 device: MFU"
    best = max(p["rows"], key=lambda r: r["mfu_pct"], default=None)
    note = "; ".join(f"micro {e['micro']} failed: {e['error'][:80]}" for e in p["errors"])
    if best is None:
        return [_row(name, None, "", ">= 45 %", None, run, note)]
    shown = (
        f"{best['mfu_pct']:.1f} % (micro {best['micro']:.0f} x {best['accum']:.0f}, update "
        f"{best['update_s']:.3f} s, peak {best['peak_gib']:.1f} GiB)"
    )
    return [_row(name, best["mfu_pct"], shown, ">= 45 %", lambda v: v >= 45, run, note)]


def rows_agent(p: dict, run: dict, s: dict) -> list[dict]:
    from sketcher_jax.models import get_model_config  # no backend is started by importing the config

    H = get_model_config(s["variant"]).action_horizon
    by_batch, scan = {int(r["batch"]): r for r in p["rows"]}, p.get("scan")
    b1, bn = s["agent_batches"]
    out = []
    for b, target, limit in ((b1, "<= 2.5 ms/token", 2.5), (bn, "<= 6 ms/token", 6.0)):
        r = by_batch.get(b)
        name = f"reasoning decode, {s['variant']}, batch {b}: ms per token step"
        if r is None:
            out.append(_row(name, None, "", target, None, run))
            continue
        shown = f"{r['token_ms']:.2f} ms/token ({r['tokens']:.0f} tokens, {r['tokens_per_s']:.0f} tokens/s)"
        note = f"layers under nn.scan: {scan['token_ms']:.2f} ms/token" if scan and b == b1 else ""
        out.append(_row(name, r["token_ms"], shown, target, lambda v, lim=limit: v <= lim, run, note))
    r = by_batch.get(b1)
    name = f"200-token sketch, {s['variant']}, batch {b1}: decide + 200 reasoning tokens"
    if r is None:
        out.append(_row(name, None, "", "<= 0.5 s", None, run))
    else:
        n = max(r["tokens"], 1)
        sec = (r["decide_ms"] + r["reason_ms"] * 200 / n) / 1e3
        note = "" if n == 200 else f"reasoning scaled from {n:.0f} tokens"
        shown = f"{sec:.3f} s (decide {r['decide_ms']:.1f} ms + reason {r['reason_ms']:.1f} ms)"
        out.append(_row(name, sec, shown, "<= 0.5 s", lambda v: v <= 0.5, run, note))
    name = f"action chunk (H={H}, 10 flow steps), {s['variant']}, batch {b1}"
    if r is None:
        out.append(_row(name, None, "", "<= 20 ms", None, run))
    else:
        note = f"layers under nn.scan: {scan['act_ms']:.1f} ms" if scan else ""
        out.append(_row(name, r["act_ms"], f"{r['act_ms']:.1f} ms", "<= 20 ms", lambda v: v <= 20, run, note))
    q = p.get("int8")
    if q is not None:  # the same calls with int8 weight-only trunk matrices (`Policy(quantize="int8")`)
        agree = f"greedy tokens equal to bf16: {q['same']:.0f} of {q['total']:.0f} (random weights)"
        name = f"reasoning decode, {s['variant']}, batch {b1}, int8 weights: ms per token step"
        out.append(
            _row(
                name,
                q["token_ms"],
                f"{q['token_ms']:.2f} ms/token",
                "<= 2.5 ms/token",
                lambda v: v <= 2.5,
                run,
                agree,
            )
        )
        sec = (q["decide_ms"] + q["token_ms"] * 200) / 1e3
        name = f"200-token sketch, {s['variant']}, batch {b1}, int8 weights"
        shown = f"{sec:.3f} s (decide {q['decide_ms']:.1f} ms + 200 x {q['token_ms']:.2f} ms)"
        out.append(_row(name, sec, shown, "<= 0.5 s", lambda v: v <= 0.5, run))
    return out


def _si(x: float) -> str:
    return f"{x / 1e6:.2f}M" if x >= 1e6 else f"{x / 1e3:.1f}k" if x >= 1e3 else f"{x:.1f}"


def _per_envs(rows: list[dict], key: str) -> str:
    return ", ".join(f"{r['envs']:.0f} envs: {_si(r[key])}" for r in rows if r[key] == r[key])


def rows_mjx(p: dict, run: dict, s: dict) -> list[dict]:
    envs = "/".join(f"{int(e) // 1024}k" if int(e) % 1024 == 0 else e for e in s["envs"].split(","))
    out = []
    for key, min_envs, target, limit, label in (
        ("steps_per_s", 4096, ">= 1M steps/s at >= 4k envs", 1e6, "MJX physics steps/s"),
        ("frames_per_s", 1024, ">= 30k frames/s at >= 1k envs", 3e4, "rendered frames/s"),
    ):
        name = f"{label}, tidy_table, {envs} envs" + (
            ", ego + wrist 224x224" if key == "frames_per_s" else ""
        )
        rows = [r for r in p["rows"] if r.get(key, float("nan")) == r.get(key, float("nan"))]
        big = [r for r in rows if r["envs"] >= min_envs]
        note = "" if big or not rows else f"no env count >= {min_envs} ran: best of those that did"
        best = max(big or rows, key=lambda r: r[key], default=None)
        if best is None:
            out.append(_row(name, None, "", target, None, run))
            continue
        shown = f"{best[key]:,.0f} at {best['envs']:.0f} envs ({_per_envs(rows, key)})"
        out.append(_row(name, best[key], shown, target, lambda v, lim=limit: v >= lim, run, note))
    return out


def rows_serve(p: dict, run: dict, s: dict) -> list[dict]:
    one, batched = p["loads"].get(1), p["loads"].get(8)
    head = f"policy server, {s['serve_variant']}, 8 clients x {s['serve_requests']} requests"
    note = "" if p["passed"] or run["timed_out"] else "the bench reported FAIL (a failed request)"
    if one is None or batched is None:
        return [
            _row(f"{head}: batched / one-at-a-time throughput", None, "", ">= 4x", None, run),
            _row(f"{head}: p99 latency, batched", None, "", "reported", None, run),
        ]
    ratio = batched["requests_per_s"] / one["requests_per_s"]
    shown = (
        f"{ratio:.2f}x ({batched['requests_per_s']:.1f} vs {one['requests_per_s']:.1f} req/s, "
        f"mean batch {batched['mean_batch_size']:.2f})"
    )
    p99 = batched["latency_ms"]["p99"]
    lat = f"{p99:.1f} ms (one at a time {one['latency_ms']['p99']:.1f} ms; "
    lat += f"p50 {batched['latency_ms']['p50']:.1f} ms)"
    return [
        _row(f"{head}: batched / one-at-a-time throughput", ratio, shown, ">= 4x", at_least(4), run, note),
        _row(f"{head}: p99 latency, batched", p99, lat, "reported", None, run, note),
    ]


ROWS = {"train": rows_train, "agent": rows_agent, "serve": rows_serve, "mjx": rows_mjx}


def profiles(text: str) -> list[str]:
    """The `profile ...:` blocks a row printed (`profiling.format_summary`: a header + indented lines)."""
    return re.findall(r"^profile .*(?:\n  .*)*", text, flags=re.MULTILINE)


def markdown(info: dict, lines: list[dict], logs: dict[str, str] | None = None) -> str:
    dev = f"{info['device']} (jax {info['jax']})"
    out = [
        f"device: {info['device']} ({info['platform']}), jax {info['jax']}, date {info['date']}, "
        f"suite: `{info['command']}`, total {info['wall_s']:.0f} s of a {info['budget_s']:.0f} s budget",
        "",
        "| date | device | row | measured | target | status | command |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in lines:
        cells = (info["date"], dev, r["name"], r["measured"], r["target"], f"**{r['status']}**")
        out.append("| " + " | ".join(cells) + f" | `{r['command']}` |")
    blocks = [b for text in (logs or {}).values() for b in profiles(text)]
    if blocks:
        out += ["", "Profiles (per call; `sketcher_jax.profiling`):", "", "```", *blocks, "```"]
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="/tmp/speed_suite", help="logs, table.md and results.json go here")
    ap.add_argument("--smoke", action="store_true", help="tiny model, few envs / iterations (CPU check)")
    ap.add_argument("--budget-s", type=float, default=None, help="whole suite (default 530, smoke 360)")
    ap.add_argument("--rows", default=",".join(ORDER), help=f"a subset of {','.join(ORDER)}")
    ap.add_argument("--train-micro", default=None, help="train_bench --micro (default 32, smoke 4)")
    ap.add_argument("--mjx-envs", default=None, help="mjx_envs.bench --envs (default 1024,4096,16384)")
    ap.add_argument("--peak-tflops", type=float, default=989.0, help="MFU denominator (H100/H200 bf16)")
    args = ap.parse_args()
    t_start = time.monotonic()
    budget = args.budget_s or (360.0 if args.smoke else 530.0)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    selected = [r for r in ORDER if r in args.rows.split(",")]
    s = sizes(args.smoke, args)
    cmds = commands(s, args)
    info = probe()
    info |= dict(
        date=datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d"),
        started_utc=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        command=shlex.join(["python", "benchmarks/speed_suite.py", *sys.argv[1:]]),
        budget_s=budget,
        smoke=args.smoke,
    )
    dev = f"{info['device']} ({info['platform']}), jax {info['jax']}"
    print(f"device: {dev}; budget {budget:.0f} s", flush=True)
    if info["platform"] not in ("cpu", "?"):  # else the serve bench's server would run on the CPU
        os.environ.setdefault("JAX_PLATFORMS", {"gpu": "cuda"}.get(info["platform"], info["platform"]))
    runs, lines = {}, []
    for i, row in enumerate(selected):
        argv, extra = cmds[row]
        left = budget - (time.monotonic() - t_start) - 5  # 5 s for the table at the end
        share = left * WEIGHTS[row] / sum(WEIGHTS[r] for r in selected[i:])
        log = out / f"{row}.log"
        run = dict(command=display_command(argv, extra), log=str(log))
        if share < 10:
            run |= dict(rc=None, timed_out=True, wall_s=0.0, timeout_s=share, skipped="no time left")
            parsed = PARSERS[row]("")
        else:
            t = time.monotonic() - t_start
            print(f"[{t:5.0f} s] {row}: {run['command']} (timeout {share:.0f} s)", flush=True)
            run |= run_row(argv, extra, log, share)
            parsed = PARSERS[row](log.read_text(errors="replace"))
            print(
                f"[{time.monotonic() - t_start:5.0f} s] {row}: exit {run['rc']}"
                f"{' (timed out)' if run['timed_out'] else ''} after {run['wall_s']:.0f} s",
                flush=True,
            )
            if run["rc"] != 0:
                tail = log.read_text(errors="replace").strip().splitlines()[-3:]
                print("    " + "\n    ".join(line[:200] for line in tail), flush=True)
        runs[row] = dict(run=run, parsed=parsed)
        lines += ROWS[row](parsed, run, s)
    info["wall_s"] = time.monotonic() - t_start
    logs = {r: Path(v["run"]["log"]) for r, v in runs.items() if r != "serve"}
    table = markdown(info, lines, {r: p.read_text(errors="replace") for r, p in logs.items() if p.exists()})
    (out / "table.md").write_text(table + "\n")
    (out / "results.json").write_text(json.dumps(dict(info=info, rows=lines, runs=runs), indent=1) + "\n")
    print("\n" + table, flush=True)
    print(f"\nwrote {out / 'table.md'} and {out / 'results.json'}")
    return 0 if all(r["status"] != "failed" for r in lines) else 1


if __name__ == "__main__":
    sys.exit(main())
