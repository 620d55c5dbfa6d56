"""MP4s of evaluation episodes: the ego view with the current Visual Sketch overlaid (OpenCV `draw`)
and a caption with the subtask and the agent's mode."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from sketcher_jax.sketch import Sketch, draw

MIN_SIDE = 224  # small renders (the tiny model sees 64 px) are upscaled so the overlay is legible
FONT, SCALE, LINE_H = cv2.FONT_HERSHEY_SIMPLEX, 0.4, 15
CAPTION_LINES = 3  # subtask text, wrapped to the frame's width; a longer one ends in "..."
CAPTION_H = LINE_H * (CAPTION_LINES + 1) + 6  # the caption lines, then the status line


def wrap(text: str, width: int, lines: int = CAPTION_LINES) -> list[str]:
    """`text` broken at spaces into at most `lines` lines that fit `width` px in the caption font; words
    wider than a line are cut, and text left over ends the last line with "..."."""
    fits = lambda s: cv2.getTextSize(s, FONT, SCALE, 1)[0][0] <= width  # noqa: E731
    out, words = [], text.split()
    while words and len(out) < lines:
        line = words.pop(0)
        cut = len(line)
        while cut > 1 and not fits(line[:cut]):
            cut -= 1
        if cut < len(line):  # a word wider than the frame: the rest goes on the next line
            line, rest = line[:cut], line[cut:]
            words.insert(0, rest)
        while words and fits(f"{line} {words[0]}"):
            line = f"{line} {words.pop(0)}"
        out.append(line)
    if words:
        last = out[-1]
        while last and not fits(last + "..."):
            last = last[:-1]
        out[-1] = last.rstrip() + "..."
    return out


def frame(ego: np.ndarray, sketch: Sketch | None, caption: str, status: str = "") -> np.ndarray:
    """u8[H', W', 3]: `ego` upscaled to >= MIN_SIDE px with `sketch` (ego-pixel coordinates) drawn on
    it, above a caption bar of fixed height: the subtask text wrapped to the frame's width, then
    `status` (step and mode)."""
    h, w = ego.shape[:2]
    f = max(1, int(np.ceil(MIN_SIDE / min(h, w))))
    img = cv2.resize(np.ascontiguousarray(ego), (w * f, h * f), interpolation=cv2.INTER_NEAREST)
    if sketch is not None:
        img = draw(img, sketch.scaled(f), thickness=max(2, f // 2))
    width = img.shape[1] - 8
    rows = wrap(caption, width) + [""] * CAPTION_LINES
    rows = rows[:CAPTION_LINES] + wrap(status, width, lines=1)
    bar = np.full((CAPTION_H, img.shape[1], 3), 20, np.uint8)
    for row, text in enumerate(rows):
        colour = (235, 235, 235) if row < CAPTION_LINES else (150, 210, 255)
        cv2.putText(bar, text, (4, LINE_H * (row + 1)), FONT, SCALE, colour, 1, cv2.LINE_AA)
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
