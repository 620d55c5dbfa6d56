"""MP4s of evaluation episodes: the ego view with the current Visual Sketch overlaid (OpenCV `draw`)
and a caption with the subtask and the agent's mode."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from sketcher_jax.sketch import Sketch, draw

MIN_SIDE = 224  # small renders (the tiny model sees 64 px) are upscaled so the overlay is legible
CAPTION_H = 36


def frame(ego: np.ndarray, sketch: Sketch | None, caption: str, status: str = "") -> np.ndarray:
    """u8[H', W', 3]: `ego` upscaled to >= MIN_SIDE px with `sketch` (ego-pixel coordinates) drawn on
    it, above a two-line caption (the subtask text, then `status`)."""
    h, w = ego.shape[:2]
    f = max(1, int(np.ceil(MIN_SIDE / min(h, w))))
    img = cv2.resize(np.ascontiguousarray(ego), (w * f, h * f), interpolation=cv2.INTER_NEAREST)
    if sketch is not None:
        img = draw(img, sketch.scaled(f), thickness=max(2, f // 2))
    bar = np.full((CAPTION_H, img.shape[1], 3), 20, np.uint8)
    for row, text in enumerate((caption, status)):
        cv2.putText(bar, text[:64], (4, 14 + 16 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (235, 235, 235), 1)
    return np.concatenate([img, bar], axis=0)


class VideoWriter:
    """Collects frames per env and writes `<dir>/<name>_env<i>.mp4` (mp4v codec) on `close()`."""

    def __init__(self, directory: str | Path, name: str, envs: int, fps: float):
        self.directory = Path(directory).expanduser()
        self.directory.mkdir(parents=True, exist_ok=True)
        self.name, self.fps = name, float(fps)
        self.frames: dict[int, list[np.ndarray]] = {i: [] for i in range(envs)}

    def add(self, env: int, image: np.ndarray) -> None:
        if env in self.frames:
            self.frames[env].append(image)

    def close(self) -> list[Path]:
        paths = []
        for i, frames in self.frames.items():
            if not frames:
                continue
            path = self.directory / f"{self.name}_env{i}.mp4"
            h, w = frames[0].shape[:2]
            out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            if not out.isOpened():
                raise OSError(f"OpenCV cannot write {path} (no mp4v encoder in this build)")
            for fr in frames:
                out.write(cv2.cvtColor(fr, cv2.COLOR_RGB2BGR))
            out.release()
            paths.append(path)
        return paths
