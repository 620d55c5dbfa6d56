"""The server against the real `openpi-client` 0.1.2 from PyPI, run in its own virtualenv (it pins
numpy < 2) as a robot-side process: metadata, action chunks for a short episode of MJX observations,
error replies, ActionChunkBroker, and refusal without the API key.

The virtualenv is cached under ~/.cache/sketcher_jax/openpi_client_venv (override with
$SKETCHER_OPENPI_CLIENT_VENV). Without network access the test is skipped, except under CI, where
failing to install the client is an error."""

import fcntl
import json
import os
import queue
import re
import subprocess
import sys
import threading
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

CLIENT = "openpi-client==0.1.2"
# openpi-client 0.1.2 imports typing_extensions without declaring it (older websockets pulled it in).
EXTRA = ("typing_extensions",)
VENV = Path(
    os.environ.get("SKETCHER_OPENPI_CLIENT_VENV", "~/.cache/sketcher_jax/openpi_client_venv")
).expanduser()
SCRIPT = Path(__file__).with_name("openpi_client_script.py")
KEY = "test-key-123"
STEPS = 3


def _unavailable(reason: str):
    if os.environ.get("CI"):
        pytest.fail(f"CI must run the openpi-client test: {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def client_python():
    """The python of a virtualenv holding openpi-client (created once, under a file lock)."""
    py, marker = VENV / "bin" / "python", VENV / ".sketcher-ready"
    VENV.parent.mkdir(parents=True, exist_ok=True)
    with open(VENV.parent / ".openpi_client_venv.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if marker.is_file() and marker.read_text() == " ".join((CLIENT, *EXTRA)) and py.exists():
            return py
        r = subprocess.run(
            [sys.executable, "-m", "venv", "--clear", str(VENV)], capture_output=True, text=True
        )
        if r.returncode:
            _unavailable(f"cannot create a virtualenv at {VENV}: {r.stderr.strip()[-500:]}")
        r = subprocess.run(
            [str(py), "-m", "pip", "install", "--disable-pip-version-check", "-q", CLIENT, *EXTRA],
            capture_output=True,
            text=True,
            timeout=900,
        )
        if r.returncode:
            _unavailable(
                f"pip cannot install {CLIENT} (no package index reachable?): {r.stderr.strip()[-800:]}"
            )
        marker.write_text(" ".join((CLIENT, *EXTRA)))
    return py


@pytest.fixture(scope="module")
def observations(tmp_path_factory):
    """A short open-loop episode of real MJX stack_blocks observations (64 px), as the client sends them."""
    import mjx_envs
    from mjx_envs.evaluate import batched_env_fns

    env = mjx_envs.make("stack_blocks", image_width=64, image_height=64)
    reset, observe, step = batched_env_fns(env)
    state = reset(jax.random.split(jax.random.key(3), 1))
    tvars = jax.device_get(state.info["task"])
    instruction = env.instruction({k: v[0] for k, v in tvars.items()}, seed=0)
    ego, wrist, proprio = [], [], []
    for t in range(STEPS):
        e, w, _ = jax.device_get(observe(state))
        ego.append(e[0])
        wrist.append(w[0])
        proprio.append(np.asarray(state.obs["state"])[0])
        if t + 1 < STEPS:
            state = step(state, jnp.zeros((1, 5)))
    path = tmp_path_factory.mktemp("obs") / "episode.npz"
    np.savez(path, ego=np.stack(ego), wrist=np.stack(wrist), state=np.stack(proprio), instruction=instruction)
    return path


def start_server(args, timeout=300):
    """Starts `python -m sketcher_jax.serve ARGS --port 0` and returns (process, port) once it listens."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sketcher_jax.serve", *args, "--port", "0", "--log-level", "WARNING"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        cwd=Path(__file__).parents[2],
    )
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    seen = []
    while True:
        try:
            line = lines.get(timeout=timeout)
        except queue.Empty:
            proc.kill()
            raise RuntimeError(f"the server did not start in {timeout} s:\n{''.join(seen)}") from None
        seen.append(line)
        if m := re.search(r"listening on ws://[^:]+:(\d+)", line):
            return proc, int(m.group(1))
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with {proc.returncode}:\n{''.join(seen)}")


@pytest.fixture(scope="module")
def server(tiny_export):
    proc, port = start_server(
        ["--policy", str(tiny_export), "--action-dim", "5", "--api-key", KEY, "--max-reasoning-tokens", "24"]
    )
    yield port
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()


def test_real_openpi_client(client_python, server, observations):
    r = subprocess.run(
        [str(client_python), str(SCRIPT), "127.0.0.1", str(server), KEY, str(observations)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    out = json.loads(r.stdout.split("RESULT ", 1)[1])
    assert out["numpy"].startswith("1.")  # the client's own numpy < 2, not ours
    meta = out["metadata"]
    assert meta["server"] == "sketcher-jax" and meta["action_dim"] == 5 and meta["chunk_length"] == 4
    assert meta["observation_keys"]["base"] == "observation/image"
    assert len(out["steps"]) == STEPS
    for t, s in enumerate(out["steps"]):
        assert s["shape"] == [4, 5] and s["dtype"] == "float32" and s["finite"]
        assert s["mode"] in ("action", "reasoning") and s["episode_step"] == t
        assert s["sketch"] is None or s["sketch"].startswith("{")
        assert {"infer_ms", "queue_ms"} <= set(s["timing"])
    assert "prev_total_ms" in out["steps"][1]["timing"]
    assert "missing observation key 'observation/wrist_image'" in out["error"]
    assert out["after_error"] == [4, 5]
    assert out["broker"] == [[5]] * 5  # one action per call, a new chunk after 4
    for name in ("refused_without_key", "refused_wrong_key"):
        assert out[name] is not None and "401" in out[name], out[name]
