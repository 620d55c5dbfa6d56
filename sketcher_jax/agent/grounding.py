"""Self-grounding of a Visual Sketch (`AgentConfig.ground_sketch`).

Stage 1 teaches the backbone to answer box and point questions about a subtask ("Locate the object to
move for: ...", "Point to where the object must go for: ..."), and with `data.replay_share` stage 3
keeps those answers sharp while the sketch the reasoning writes drifts: on the GPU (RESULTS, session
23) the same export answered stage 1's goal question within 0.7 px and drew its sketch's goal star
16 px off. Grounding asks the model those questions again for the subtask its reasoning just chose, on
the current view, and puts the answers into the sketch: its first box (the object to move), its
second box (the reference object, where it has one), its grasp point and its goal star, with the
first arrow re-anchored from the grasp point to the goal star, as the annotation draws it. A question
whose answer does not hold the right count of numbers leaves that primitive as the reasoning drew it.
No ground truth is read: the model corrects itself with a skill it was trained on.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping

import numpy as np

from sketcher_jax.data.corpora import question_prompt
from sketcher_jax.sketch import Sketch

# question role -> (Sketch field, index in it, numbers in the answer)
ROLE_PRIMITIVE = {
    "object box": ("boxes", 0, 4),
    "reference box": ("boxes", 1, 4),
    "grasp point": ("points", 0, 2),
    "goal point": ("star_points", 0, 2),
}


def numbers(text: str) -> list[float]:
    """The numbers in an answer, in order ("(12, 40.5)" -> [12.0, 40.5])."""
    return [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?", text)]


def questions(subtask: str, sketch: Sketch) -> dict[str, str]:
    """role -> stage-1 question for every primitive of `sketch` that grounding can replace."""
    return {
        role: question_prompt(role, subtask)
        for role, (field, k, _) in ROLE_PRIMITIVE.items()
        if len(getattr(sketch, field)) > k
    }


def grounded(sketch: Sketch, answers: Mapping[str, str | None]) -> tuple[Sketch, int]:
    """`sketch` with each primitive whose answer (role -> decoded text, None: not answered) holds the right
    count of numbers replaced by it, and how many were; the first arrow runs from the grasp point to
    the goal star again where either moved. Not validated here (the agent validates the result)."""
    fields = {f: list(getattr(sketch, f)) for f in ("boxes", "points", "star_points", "arrows")}
    replaced = set()
    for role, text in answers.items():
        field, k, n = ROLE_PRIMITIVE[role]
        got = numbers(text) if text is not None else []
        if len(got) == n and len(fields[field]) > k:
            fields[field][k] = tuple(got)
            replaced.add(role)
    moved = {"grasp point", "goal point"} & replaced
    if moved and fields["arrows"] and fields["points"] and fields["star_points"]:
        fields["arrows"][0] = (*fields["points"][0], *fields["star_points"][0])
    return dataclasses.replace(sketch, **{f: tuple(v) for f, v in fields.items()}), len(replaced)


def ground_sketches(
    policy, images: np.ndarray, items: Mapping[int, tuple[str, Sketch]]
) -> dict[int, tuple[Sketch, int]]:
    """Row -> (`grounded` sketch, primitives replaced) for `items` (row -> (subtask, sketch)) of a batch of
    views u8[B, H, W, 3] (B the call's size, padding rows included): one `Policy.answer` call of B rows
    per question role that some row needs (the others ride along inactive)."""
    asked = {i: questions(subtask, sketch) for i, (subtask, sketch) in items.items()}
    answers: dict[int, dict[str, str | None]] = {i: {} for i in items}
    for role in ROLE_PRIMITIVE:
        rows = np.array([role in asked.get(i, {}) for i in range(len(images))])
        if not rows.any():
            continue
        first = asked[int(np.flatnonzero(rows)[0])][role]  # what the inactive rows are asked
        got = policy.answer(images, [asked[i][role] if rows[i] else first for i in range(len(rows))], rows)
        for i in np.flatnonzero(rows):
            answers[int(i)][role] = got[i]
    return {i: grounded(sketch, answers[i]) for i, (_, sketch) in items.items()}
