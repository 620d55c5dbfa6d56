"""Agreement of the automatic annotation with ground truth: synthetic episodes and MJX episodes."""

from __future__ import annotations

import numpy as np

from sketcher_jax.data import agreement
from tests.data import _synthetic as S


def test_synthetic_agreement_and_report():
    rows = [agreement.episode_agreement(S.episode(i), S.OBJECTS, masks=S.masks()) for i in range(2)]
    row = rows[0]
    assert row["boundary_recall"] == 1.0 and row["boundary_error"] == 0.0 and row["count_match"] == 1.0
    assert row["box_iou"] > 0.6 and row["point_error"] < 1.0 and row["star_error"] < 1.0
    # with the glitches left in, the segmentation breaks apart and recall/count suffer
    bad = agreement.episode_agreement(
        S.episode(0), S.OBJECTS, masks=S.masks(), gripper=agreement.GripperConfig(min_run=1), tol=0
    )
    assert bad["count_match"] == 0.0
    summary = agreement.summarise(rows + [bad])
    assert summary["episodes"] == 3 and np.isclose(summary["count_match"], 2 / 3)
    table = agreement.format_report({"synthetic": summary}, tol=2)
    assert table.splitlines()[0].startswith("| task | episodes | boundary recall (+-2)")
    assert "| synthetic | 3 |" in table


def test_mjx_annotation_recovers_the_env_boundaries():
    summary, rows = agreement.mjx_agreement("stack_blocks", 2, seed=0, image_size=32, chunk=2)
    assert summary["episodes"] == 2
    assert summary["boundary_recall"] == 1.0 and summary["count_match"] == 1.0
    assert summary["boundary_error"] <= 1.0
    assert summary["box_iou"] > 0.4 and summary["point_error"] < 3.0
