"""Every user mistake a CLI can detect ends in one line on stderr and exit code 2, without a traceback
(sketcher_jax.cli); MuJoCo's warp probe prints nothing."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TINY = ("--config", "configs/stage3.py:tiny")


def run(module: str, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu", SKETCHER_COMPILE_CACHE="0")
    env.pop("XLA_FLAGS", None)
    cmd = [sys.executable, "-m", module, *args]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize(
    "module, args, message",
    [
        (
            "train.main",
            (*TINY, "--workdir", "/tmp/w", "--config.num_train_stpes=5"),
            "unknown config key 'num_train_stpes'; did you mean 'num_train_steps'?",
        ),
        (
            "train.main",
            ("--config", "configs/stage3.py:huge", "--workdir", "/tmp/w"),
            "unknown variant 'huge'",
        ),
        ("train.main", (*TINY, "--workdir", "/tmp/w", "--config.num_train_steps=abc"), "'abc'"),
        ("train.main", ("--config", "configs/nope.py", "--workdir", "/tmp/w"), "configs/nope.py"),
        ("train.main", TINY, "--workdir is required"),
        ("train.main", (*TINY, "--workdir", "/tmp/w", "--config.data.path=/nonexistent"), "no dataset at"),
        (  # --no-compile-cache (the argparse CLIs' spelling) is accepted, so the config error is what remains
            "train.main",
            (*TINY, "--workdir", "/tmp/w", "--no-compile-cache", "--config.batch_size=0"),
            "batch_size must be >= 1",
        ),
        (
            "train.main",
            (*TINY, "--workdir", "/tmp/w", "--config.tokenizer_numbers=-1"),
            "tokenizer_numbers must be an int >= 0",
        ),
        ("train.export", ("--workdir", "/nonexistent", "--out", "/tmp/e"), "written by train.main?"),
        (
            "sketcher_jax.serve",
            ("--policy", "/nonexistent", "--max-batch", "0"),
            "max_batch must be an integer >= 1",
        ),
        ("mjx_envs.evaluate", ("--task", "stack_block"), "unknown task 'stack_block'"),
        ("mjx_envs.evaluate", ("--task", "stack_blocks", "--policy", "/nonexistent"), "neither"),
        (
            "mjx_envs.generate",
            ("--task", "nope", "--episodes", "1", "--out", "/tmp/g"),
            "unknown task 'nope'",
        ),
    ],
)
def test_user_errors_exit_2_in_one_line(module, args, message):
    proc = run(module, *args)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) <= 2 and message in lines[-1], proc.stderr  # argparse: usage, then the error


def test_error_line_reduces_config_file_tracebacks():
    from sketcher_jax.cli import error_line

    class Fake(Exception):
        pass

    text = "flag --config=c.py:x: Error whilst parsing config file:\n\nTraceback (most recent call last):\n  "
    text += "File \"c.py\", line 3\nValueError: unknown variant 'x'"
    assert (
        error_line(Fake(text))
        == "flag --config=c.py:x: Error whilst parsing config file: ValueError: unknown variant 'x'"
    )
    assert error_line(KeyError("no such episode")) == "no such episode"


def test_mjx_import_prints_nothing():
    proc = subprocess.run(
        [sys.executable, "-c", "import mjx_envs.env"], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0 and proc.stdout == "", proc.stdout


def test_progress_bar_redraws_rarely_into_a_log(monkeypatch):
    """Into a file (CI logs, nohup) a bar writes a line per redraw: at most one every 30 s there."""
    import io

    from sketcher_jax.cli import progress_bar

    monkeypatch.setattr(sys, "stderr", io.StringIO())
    bar = progress_bar(1000, "training", "step")
    for _ in range(1000):
        bar.update()
    bar.close()
    assert bar.mininterval == 30.0 and sys.stderr.getvalue().count("\r") <= 3, sys.stderr.getvalue()
