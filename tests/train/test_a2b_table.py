"""`benchmarks/a2b_table.py`: gpu_a2b.sh's per-row results become `train.experiment`'s table (row names
mapped, rows outside the table listed, one evaluation seed required)."""

import json
import sys
from pathlib import Path

import cv2
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

import a2b_table  # noqa: E402

from mjx_envs.evaluate import CAUSES  # noqa: E402

TASK = "place_a2b_left"


def result(successes: int, n: int = 8, seed: int = 1000, task: str = TASK) -> dict:
    """The fields of an `mjx_envs.evaluate` result that the table reads."""
    rate = successes / n
    return {
        "task": task,
        "success_rate": rate,
        "success_ci95": [max(0.0, rate - 0.2), min(1.0, rate + 0.2)],
        "subtask_completion_mean": rate,
        "subtask_completion": [rate],
        "num_envs": n,
        "failures": {c: (n - successes if c == "action" else 0) for c in CAUSES},
        "parse_failure_rate": 0.0,
        "reasoning_calls_per_episode": 1.0,
        "hitl_corrections": 0,
        "seed": seed,
        "max_steps": 70,
    }


def write(src: Path, name: str, m: dict) -> None:
    src.mkdir(parents=True, exist_ok=True)
    (src / f"eval_{name}_{m['task']}.json").write_text(json.dumps(m))


def test_rows_are_mapped_and_the_rest_listed(tmp_path, capsys):
    src, out = tmp_path / "o", tmp_path / "table"
    write(src, "full", result(4))
    write(src, "no_sketch_image", result(1))  # gpu_a2b.sh's name for the experiment's no_sketch_trained
    write(src, "full_int8", result(3))  # an option on full's export: not a row of the table
    write(src, "full", result(2, task="place_a2b_right"))  # the other rows ran on the first task only
    assert a2b_table.main([str(src), "--out", str(out), "--chart", str(tmp_path / "docs" / "c.png")]) == 0
    tab = json.loads((out / "table.json").read_text())
    assert list(tab) == ["full", "no_sketch_trained"] and tab["full"][TASK]["success_rate"] == 0.5
    printed = capsys.readouterr().out
    assert "| no_sketch_trained | 12.5 %" in printed and "not in the table: eval_full_int8" in printed
    assert "| no_sketch_trained | 12.5 % [0.0, 32.5] (0.12) | not run |" in printed
    assert cv2.imread(str(tmp_path / "docs" / "c.png")) is not None


def test_rows_on_different_layouts_are_refused(tmp_path, capsys):
    src = tmp_path / "o"
    write(src, "full", result(4))
    write(src, "gt_upper", result(6, seed=2000))
    with pytest.raises(SystemExit) as e:
        a2b_table.main([str(src), "--out", str(tmp_path / "t")])
    assert e.value.code == 2 and "different layouts (seeds [1000, 2000])" in capsys.readouterr().err
