"""The evaluate CLI with the scripted expert: metrics.json and the --video MP4s (ground-truth sketch
overlay). The checkpoint path is covered by tests/agent/test_end_to_end.py."""

import json

import cv2

from mjx_envs import evaluate


def test_expert_metrics_and_video(tmp_path):
    out, video = tmp_path / "m.json", tmp_path / "video"
    args = ["--task", "place_a2b_left", "--num-envs", "3", "--chunk", "2", "--max-steps", "5"]
    assert (
        evaluate.main([*args, "--out", str(out), "--video", str(video), "--video-envs", "1", "--no-progress"])
        == 0
    )
    m = json.loads(out.read_text())
    assert m["policy"] == "expert" and m["num_envs"] == 3 and len(m["episode_lengths"]) == 3
    assert m["success_rate"] == 0.0 and m["subtask_completion"] == [0.0]  # 5 steps are too few to finish
    assert sorted(p.name for p in video.iterdir()) == ["place_a2b_left_env0.mp4"]
    cap = cv2.VideoCapture(str(video / "place_a2b_left_env0.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5
    ok, img = cap.read()
    assert ok and img.shape[:2] == (224 + 36, 224)
