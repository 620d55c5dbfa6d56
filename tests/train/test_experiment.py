"""`python -m train.experiment` at the smallest size, every row included (tiny variant, one task, two
training episodes, two optimiser steps, two 3-step evaluation episodes, with the curriculum): the table,
its structure and chart, the same evaluation seeds for every row, a second command that finds every
phase done, a budget too small to start, and command-line mistakes (exit code 2, no traceback).

The experiment runs as a subprocess on one CPU device: the persistent compilation cache it keeps in
its workdir is then private to it, and every row after the first reuses the compiled train step and
agent functions."""

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from mjx_envs.evaluate import CAUSES
from train import experiment

REPO = Path(__file__).resolve().parents[2]
TASK = "place_a2b_left"
ARGS = ["--variant", "tiny", "--episodes", "2", "--num-envs", "2", "--tasks", TASK, "--steps", "2"]
ARGS += [
    "--max-steps",
    "3",
    "--curriculum",
    "--chunk",
    "2",
    "--set",
    "tensorboard=False",
    "--replan-every",
    "2",
]


def run(*args, timeout=1500):
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="")
    cmd = [sys.executable, "-m", "train.experiment", *args]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("experiment")
    proc = run("--workdir", str(workdir), *ARGS)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return workdir, proc.stdout


def test_table_has_every_row_and_cell(finished):
    workdir, out = finished
    tab = json.loads((workdir / "table.json").read_text())
    assert list(tab) == list(experiment.ROWS)
    for row, cells in tab.items():
        cell = cells[TASK]
        assert cell["n"] == 2 and 0.0 <= cell["success_rate"] <= 1.0, row
        lo, hi = cell["ci95"]
        assert 0.0 <= lo <= cell["success_rate"] <= hi <= 1.0
        assert 0.0 <= cell["subtask_completion"] <= 1.0
        assert list(cell["failures"]) == list(CAUSES)
        assert sum(cell["failures"].values()) == round(cell["n"] * (1 - cell["success_rate"]))
    assert "all phases done" in out
    md = (workdir / "table.md").read_text()
    assert all(f"| {row} |" in md for row in experiment.ROWS)


def test_rows_share_data_seeds_and_exports(finished):
    workdir, _ = finished
    metrics = {
        row: json.loads((workdir / "eval" / row / f"{TASK}.json").read_text()) for row in experiment.ROWS
    }
    assert {m["seed"] for m in metrics.values()} == {0} and {m["max_steps"] for m in metrics.values()} == {3}
    for row in ("no_sketch_eval", "full_grounded", "hitl_oracle", "hitl_oracle_target", "gt_upper"):
        assert metrics[row]["run"] == "full" and not (workdir / "runs" / row).exists()
    assert metrics["no_sketch_eval"]["agent_config"]["ablate"] == "no_sketch"
    assert [r for r, m in metrics.items() if m["agent_config"]["ground_sketch"]] == ["full_grounded"]
    assert {m["agent_config"]["replan_every"] for m in metrics.values()} == {2}
    assert metrics["task_level"]["agent_config"]["ablate"] == "task_level"
    assert (
        metrics["hitl_oracle_target"]["hitl_mode"] == "oracle_target"
        and metrics["hitl_oracle"]["hitl"] == "OracleCorrector"
        and metrics["gt_upper"]["hitl"] == "GroundTruthSketcher"
    )
    # The curriculum: full starts from stage 1 -> 2, no_stage1 from stage 2 alone, no_stage2 from stage 1.
    init = {
        name: json.loads((workdir / "runs" / name / "train" / "assets" / "config.json").read_text())[
            "init_from"
        ]
        for name in ("full", "no_stage1", "no_stage2", "stage1+2", "no_box")
    }
    assert init["full"].endswith("runs/stage1+2/export") and init["no_box"] == init["full"]
    assert init["no_stage1"].endswith("runs/stage2/export") and init["no_stage2"].endswith(
        "runs/stage1/export"
    )
    assert init["stage1+2"].endswith("runs/stage1/export")
    cfg = json.loads((workdir / "runs" / "no_box" / "train" / "assets" / "config.json").read_text())
    assert cfg["data"]["sketch_primitives"] == ["keypoint", "arrow"] and cfg["tensorboard"] is False
    assert (workdir / "video" / "full" / f"{TASK}_env0.mp4").is_file()


def test_chart(finished):
    workdir, _ = finished
    img = cv2.imread(str(workdir / "chart.png"))
    assert img is not None and img.shape[0] > 22 * len(experiment.ROWS) and img.shape[1] > 400
    assert (img < 128).any()  # something is drawn


def test_second_command_skips_every_phase(finished):
    workdir, _ = finished
    stamp = (workdir / "runs" / "full" / "train.json").stat().st_mtime_ns
    proc = run("--workdir", str(workdir), *ARGS, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (
        "start " not in proc.stdout and proc.stdout.count("skip ") == 1 + 3 * 2 + 10 * 2 + 15
    )  # data, 13 runs (stage 1, stage 2, 11 of stage 3, each trained and exported), 15 evaluations
    assert (workdir / "runs" / "full" / "train.json").stat().st_mtime_ns == stamp


def test_budget_too_small_to_start(tmp_path):
    proc = run("--workdir", str(tmp_path), *ARGS, "--time-budget", "5", timeout=300)
    assert proc.returncode == experiment.EXIT_LEFT, proc.stderr[-3000:]
    assert (
        "stop before data" in proc.stdout and "phases left" in proc.stdout and "eval gt_upper" in proc.stdout
    )
    assert (tmp_path / "table.json").read_text().strip() == "{}" and (tmp_path / "chart.png").is_file()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--rows", "full,nope"], "unknown rows ['nope']; rows: full, full_grounded, no_sketch_trained"),
        (["--rows", "no_stage1"], "add --curriculum"),
        (["--variant", "huge"], "unknown variant 'huge'"),
        (["--tasks", "juggle"], "unknown tasks ['juggle']"),
        (["--set", "optimizer.nope=1"], "unknown config key 'optimizer.nope'"),
        (["--set", "batch_size='x'"], "config key 'batch_size'"),
        (["--set", "data.tasks=['a']"], "use --variant / --tasks"),
        (["--steps", "0"], "--steps must be >= 1"),
        (["--replan-every", "0"], "--replan-every must be >= 1, got 0"),
    ],
)
def test_usage_errors(tmp_path, capsys, args, message):
    assert experiment.main(["--workdir", str(tmp_path / "x"), *args]) == experiment.EXIT_USAGE
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_workdir_made_with_other_settings(tmp_path, capsys):
    experiment.write_json(tmp_path / experiment.SPEC_FILE, {"variant": "small"})
    assert experiment.main(["--workdir", str(tmp_path), "--variant", "tiny"]) == experiment.EXIT_USAGE
    assert "other settings (" in capsys.readouterr().err
