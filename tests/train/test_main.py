"""train.main end to end on a synthetic dataset: metrics, checkpoints, exact resume after SIGKILL,
clean stop on SIGTERM, config errors before anything compiles."""

import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from configs import stage3
from sketcher_jax.data import write_dataset
from tests.data import _synthetic as synthetic
from train.main import train

STEPS = 40
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "synthetic"
    write_dataset(path, [synthetic.episode(i) for i in range(3)])
    return path


def config(dataset, **overrides):
    cfg = stage3.get_config("tiny")
    cfg.data.path = str(dataset)
    cfg.num_train_steps = STEPS
    cfg.batch_size = 8  # one sample per fake CPU device (the subprocesses see the same 8 devices)
    cfg.log_every = 1
    cfg.checkpoint_every = 10
    cfg.data.state_dims = synthetic.STATE_DIM  # the synthetic proprio has 5 dims (MJX's: 13, 6 seen)
    for k, v in overrides.items():
        node = cfg
        *parents, leaf = k.split(".")
        for p in parents:
            node = node[p]
        node[leaf] = v
    return cfg


def losses(workdir):
    rows = [json.loads(line) for line in (Path(workdir) / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows}


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("ref")
    last = train(config(dataset), workdir)
    return workdir, last


def test_uninterrupted_run(reference):
    workdir, last = reference
    ref = losses(workdir)
    assert sorted(ref) == list(range(1, STEPS + 1))
    assert np.mean([ref[s] for s in range(STEPS - 4, STEPS + 1)]) < np.mean([ref[s] for s in range(1, 6)])
    for key in (
        "loss",
        "text_loss",
        "action_loss",
        "gate_accuracy",
        "grad_norm",
        "lr/llm",
        "lr/expert",
        "samples_per_s",
        "tokens_per_s",
        "step_time",
        "mfu",
    ):
        assert key in last, key
    # tiny is trained from scratch: every tower learns, and each trained group's gradient is logged
    assert all(f"{k}/vision" in last for k in ("lr", "grad_norm"))
    steps = sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
    assert steps[-1] == STEPS and len(steps) <= 3
    for name in ("config.json", "model_config.json", "tokenizer.model", "norm_stats.json"):
        assert (workdir / "assets" / name).exists(), name


def _start(dataset, workdir):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    cmd = [
        sys.executable,
        "-m",
        "train.main",
        "--config",
        "configs/stage3.py:tiny",
        "--workdir",
        str(workdir),
        f"--config.data.path={dataset}",
        f"--config.num_train_steps={STEPS}",
        "--config.batch_size=8",
        "--config.log_every=1",
        "--config.checkpoint_every=10",
        f"--config.data.state_dims={synthetic.STATE_DIM}",
    ]
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _wait_for(pred, proc, timeout=300):
    t0 = time.time()
    while not pred():
        if proc.poll() is not None:
            raise AssertionError(f"trainer exited early:\n{proc.stdout.read().decode()[-3000:]}")
        assert time.time() - t0 < timeout, "timed out"
        time.sleep(0.02)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_resume_after_signal_gives_identical_losses(dataset, reference, tmp_path, sig, caplog):
    ref = losses(reference[0])
    proc = _start(dataset, tmp_path)
    metrics = tmp_path / "metrics.jsonl"
    saved10 = tmp_path / "checkpoints" / "10"  # Orbax renames a finished save into place
    _wait_for(lambda: saved10.is_dir() and len(metrics.read_text().splitlines()) >= 12, proc)
    proc.send_signal(sig)
    rc = proc.wait(timeout=120)
    if sig == signal.SIGTERM:
        assert rc == 0, proc.stdout.read().decode()[-3000:]  # saved a final checkpoint, exited cleanly
    first = losses(tmp_path)
    assert len(first) < STEPS
    n_first = len(metrics.read_text().splitlines())
    latest = max(int(p.name) for p in (tmp_path / "checkpoints").iterdir() if p.name.isdigit())
    assert latest >= 10
    if sig == signal.SIGTERM:
        assert latest == max(first)  # the final checkpoint is at the step it stopped on
    with caplog.at_level(logging.INFO, logger="train"):
        train(config(dataset), tmp_path)  # resumes from the latest readable checkpoint
    assert f"resumed from step {latest} " in caplog.text
    rows = [json.loads(line) for line in metrics.read_text().splitlines()]
    assert rows[n_first]["step"] == latest + 1  # the restarted run's first step follows the checkpoint
    resumed = {}
    for r in rows:  # steps logged after the restart overwrite the ones lost with the kill
        resumed[r["step"]] = r["loss"]
    assert sorted(resumed) == list(range(1, STEPS + 1))
    np.testing.assert_allclose(
        [resumed[s] for s in range(1, STEPS + 1)], [ref[s] for s in range(1, STEPS + 1)], rtol=1e-6
    )


def test_corrupt_latest_checkpoint_falls_back(dataset, reference, tmp_path, caplog):
    import shutil

    shutil.copytree(reference[0] / "checkpoints", tmp_path / "checkpoints")
    latest = tmp_path / "checkpoints" / str(STEPS)
    for f in latest.rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "state" in str(f):
            f.write_bytes(b"garbage")
    with caplog.at_level(logging.INFO, logger="train"):
        last = train(config(dataset, num_train_steps=STEPS), tmp_path)
    assert f"checkpoint at step {STEPS} is unreadable" in caplog.text
    assert f"resumed from step {STEPS - 10} " in caplog.text
    assert min(losses(tmp_path)) == STEPS - 9  # resumed from step 30 and re-ran 31..40
    assert last["step"] == STEPS
    assert [p.name.split("-")[0] for p in (tmp_path / "checkpoints_unreadable").iterdir()] == [str(STEPS)]


def test_resume_with_ema_turned_on_stops_and_keeps_the_checkpoints(dataset, reference, tmp_path):
    """The reference run has no EMA; resuming its checkpoints with the EMA on names the checkpoint
    and the EMA leaves it lacks, trains nothing and moves no checkpoint."""
    import shutil

    from train.checkpointing import CheckpointMismatchError

    shutil.copytree(reference[0] / "checkpoints", tmp_path / "checkpoints")
    before = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    with pytest.raises(CheckpointMismatchError) as info:
        train(config(dataset, **{"optimizer.ema_decay": 0.999}), tmp_path)
    message = str(info.value)
    assert str(tmp_path / "checkpoints" / str(STEPS)) in message
    assert "ema_params." in message and "not in the checkpoint" in message
    assert all(d.startswith("ema_params.") for d in info.value.differences)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == before
    assert not (tmp_path / "checkpoints_unreadable").exists()
    assert not (tmp_path / "metrics.jsonl").exists()


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"batch_size": 6, "grad_accumulation": 4}, "multiple of grad_accumulation"),
        ({"optimizer.frozen": ("vision", "decoder")}, "unknown groups"),
        ({"model.remat": "sometimes"}, "remat"),
        ({"mesh.data": 3}, "mesh"),
        ({"mesh.data": 2, "mesh.fsdp": 2, "mesh.tensor": 2}, "miscompiles in XLA"),
        ({"batch_size": 4}, "divide over the 8 data-parallel devices"),
        ({"data.max_len": 40}, "no room for text"),
        ({"data.max_len": 60}, "leaves only 7 text tokens"),
        ({"data.state_dims": 6}, "data.state_dims=6 but the dataset's state has 5 dims"),
        ({"data.reasoning_share": 1.0}, "data.reasoning_share must be in"),
        ({"data.action_text_len": 64}, "data.action_text_len=64: a batch of 8 cannot be split"),
    ],
)
def test_config_errors(dataset, tmp_path, overrides, message):
    with pytest.raises(ValueError, match=message):
        train(config(dataset, **overrides), tmp_path)


def test_action_text_len_takes_one_update_over_a_reasoning_and_an_action_part(dataset, tmp_path):
    """data.action_text_len: every update is two micro-steps (a reasoning part, then an action part cut to
    K text tokens); logged rows count micro-steps and report each loss from the part that has it."""
    cfg = config(dataset, batch_size=16, num_train_steps=2, log_every=2, **{"data.action_text_len": 64})
    last = train(cfg, tmp_path)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4] and last["step"] == 4
    for r in rows:  # 8 reasoning samples' targets, 8 action samples' chunks
        assert r["text_tokens"] > 8 * 10 and r["action_elements"] > 0 and r["action_loss"] > 0
        assert r["loss"] > r["text_loss"] + r["action_loss"]  # + the action part's gate CE


def test_export_loads_on_any_device_count(reference, tmp_path):
    import jax

    from sketcher_jax import checkpoints, sharding
    from sketcher_jax.models import SketcherModel
    from train.export import export, latest_params

    workdir, _ = reference
    out = export(workdir, tmp_path / "export")
    params, mcfg, meta = checkpoints.load_export(out)  # one device
    assert meta["extra"]["step"] == STEPS and (out / "assets" / "tokenizer.model").exists()
    mesh = sharding.make_mesh(data=2, fsdp=4)
    shard = sharding.logical_sharding(SketcherModel(mcfg).abstract_params(), mesh)
    sharded, _, _ = checkpoints.load_export(out, shardings=shard)  # eight devices, FSDP
    trained, _ = latest_params(workdir)
    for a, b, c in zip(jax.tree.leaves(params), jax.tree.leaves(sharded), jax.tree.leaves(trained)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    half = export(workdir, tmp_path / "bf16", bf16=True)
    p16, m16, _ = checkpoints.load_export(half)
    assert m16.param_dtype == "bfloat16" and all(x.dtype == jax.numpy.bfloat16 for x in jax.tree.leaves(p16))


def test_init_from_an_export_and_stop_event(dataset, reference, tmp_path):
    """`--config.init_from` starts from exported (e.g. imported openpi) weights: the first loss is the
    trained model's, not a fresh init's. A `stop` event already set makes `train` run one step, save a
    checkpoint there and return (what `train.experiment` uses for its time budget)."""
    import threading

    from train.export import export

    out = export(reference[0], tmp_path / "export")
    stop = threading.Event()
    stop.set()
    last = train(config(dataset, init_from=str(out), num_train_steps=5), tmp_path / "run", stop)
    assert last["step"] == 1 and sorted(losses(tmp_path / "run")) == [1]
    assert [p.name for p in (tmp_path / "run" / "checkpoints").iterdir() if p.name.isdigit()] == ["1"]
    first = losses(tmp_path / "run")[1]
    ref = losses(reference[0])
    assert first < 0.8 * ref[1], (first, ref[1], ref[STEPS])


def test_init_from_an_export_adds_number_tokens(dataset, reference, tmp_path):
    """`tokenizer_numbers` on a run started from an export without them: the export's embedding rows are
    kept, the new rows drawn, one step trains, and the run's export loads as a policy whose tokenizer has
    the number tokens. An export whose sizes differ otherwise is refused by name."""
    import threading

    import jax

    from sketcher_jax import checkpoints
    from sketcher_jax.agent import Policy
    from sketcher_jax.models import SketcherModel
    from train.export import export
    from train.input import ConfigError
    from train.main import load_init
    from train.model import make_model

    out = export(reference[0], tmp_path / "export")
    old = checkpoints.flatten(checkpoints.load_export(out)[0])["llm/input_embedding"]
    cfg = config(dataset, init_from=str(out), num_train_steps=5, tokenizer_numbers=16)
    _, model = make_model(cfg)
    one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    shardings = checkpoints.unflatten(dict.fromkeys(checkpoints.expected_params(model.config), one))
    grown = checkpoints.flatten(load_init(cfg, model, shardings))["llm/input_embedding"]
    assert grown.shape == (old.shape[0] + 16, old.shape[1])
    np.testing.assert_array_equal(np.asarray(grown[: old.shape[0]]), np.asarray(old))
    assert 0.5 < float(np.std(np.asarray(grown[old.shape[0] :])) / np.std(np.asarray(old))) < 2

    smaller = SketcherModel(model.config.replace(vocab_size=old.shape[0] - 24))
    with pytest.raises(ConfigError, match="input_embedding"):
        load_init(cfg, smaller, shardings)

    stop = threading.Event()
    stop.set()
    train(cfg, tmp_path / "run", stop)
    policy = Policy.load(export(tmp_path / "run", tmp_path / "run_export"))
    assert policy.tokenizer.numbers == 16 and policy.model.config.vocab_size == old.shape[0] + 16
    assert policy.tokenizer.encode("7") == [policy.tokenizer.pieces + 7]


def test_export_cli_is_quiet_unless_asked(reference, tmp_path):
    """Orbax's and absl's INFO lines stay out of a CLI's output unless --verbosity=1 asks for them."""

    def export_output(*extra):
        env = dict(os.environ, JAX_PLATFORMS="cpu", SKETCHER_COMPILE_CACHE="0")
        cmd = [sys.executable, "-m", "train.export", "--workdir", str(reference[0]), "--overwrite", *extra]
        proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
        return [line for line in (proc.stdout + proc.stderr).splitlines() if line.strip()]

    quiet = export_output("--out", str(tmp_path / "quiet"))
    assert quiet == [f"exported to {tmp_path / 'quiet'}"], quiet
    verbose = export_output("--out", str(tmp_path / "verbose"), "--verbosity=1")
    assert len(verbose) > 3 and any("checkpoint" in line.lower() for line in verbose[:-1]), verbose
