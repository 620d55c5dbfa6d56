"""End to end on the CPU with `tiny`: MJX demonstrations -> a few training steps (with the in-training
closed-loop evaluation and TensorBoard events) -> export -> the evaluate CLI drives 2 envs closed loop
with the agent (oracle HITL and video on). Checks the plumbing and that the metrics are well formed,
not success."""

import json

import cv2
import pytest

from configs import stage3
from mjx_envs import evaluate
from mjx_envs.generate import write_generated
from sketcher_jax.agent import Policy, PolicyError
from train.export import export
from train.main import train

STEPS = 8


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    write_generated(root / "data", ("stack_blocks",), 2, seed=0, image_size=64, chunk=2, progress=False)
    cfg = stage3.get_config("tiny")
    cfg.data.path = str(root / "data")
    cfg.num_train_steps, cfg.batch_size, cfg.log_every, cfg.checkpoint_every = 3, 8, 1, 3
    cfg.eval_every, cfg.eval_num_envs, cfg.eval_max_steps, cfg.eval_tasks = 2, 2, 3, ("stack_blocks",)
    train(cfg, root / "run")
    return export(root / "run", root / "export")


def test_in_training_evaluation_and_tensorboard(exported):
    run = exported.parent / "run"
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if "eval/success_rate" in r]
    assert [r["step"] for r in evals] == [2, 3]  # every eval_every steps and at the end
    for r in evals:
        assert 0.0 <= r["eval/stack_blocks/success_rate"] <= 1.0
        assert r["eval/stack_blocks/reasoning_calls_per_episode"] >= 0 and r["eval/seconds"] > 0
    assert [r["step"] for r in rows if "loss" in r] == [1, 2, 3]
    events = list((run / "tensorboard").glob("events.out.tfevents.*"))
    assert events and all(e.stat().st_size > 0 for e in events)


def test_evaluate_cli_with_a_checkpoint(exported, tmp_path):
    out = tmp_path / "metrics.json"
    args = ["--task", "stack_blocks", "--policy", str(exported), "--num-envs", "2", "--chunk", "2"]
    args += ["--max-steps", str(STEPS), "--out", str(out), "--hitl", "oracle", "--video", str(tmp_path / "v")]
    assert evaluate.main([*args, "--no-progress"]) == 0
    m = json.loads(out.read_text())
    assert m["policy"] == str(exported) and m["num_envs"] == 2 and m["hitl"] == "OracleCorrector"
    assert 0.0 <= m["success_rate"] <= 1.0 and m["success_ci95"][0] <= m["success_ci95"][1]
    assert len(m["subtask_completion"]) == 2 and len(m["episode_lengths"]) == 2
    assert m["decisions"] >= 2 and m["action_chunks"] >= 2
    assert m["reasoning_calls_per_episode"] >= 0 and m["parse_failures"] >= 0
    split = m["time_split_s"]
    assert set(split) == {"prefill_s", "reasoning_s", "action_s", "agent_host_s", "render_s", "physics_s"}
    assert all(v >= 0 for v in split.values()) and split["physics_s"] > 0
    assert m["steps_run"] == [STEPS] or m["success_rate"] == 1.0
    for i in range(2):
        cap = cv2.VideoCapture(str(tmp_path / "v" / f"stack_blocks_env{i}.mp4"))
        assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == m["steps_run"][0]
        ok, img = cap.read()
        assert ok and img.shape[1] == 256


def test_policy_load_errors(exported, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(exported, broken)
    (broken / "assets" / "tokenizer.model").unlink()
    with pytest.raises(PolicyError, match="tokenizer.model is missing"):
        Policy.load(broken)
    with pytest.raises(SystemExit):
        evaluate.main(["--task", "stack_blocks", "--policy", str(tmp_path / "nowhere")])
    with pytest.raises(SystemExit):
        evaluate.main(["--task", "no_such_task", "--policy", "expert"])


def test_policy_loads_from_a_relative_path(exported, monkeypatch):
    """As the README's quickstart calls it (`--policy runs/quickstart/export`)."""
    monkeypatch.chdir(exported.parent)
    policy = Policy.load(exported.name)
    assert policy.image_size == 64 and policy.norm_stats is not None
