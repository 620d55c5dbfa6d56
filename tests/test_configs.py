"""Training recipes per variant (issue 14, defect 1): from-scratch variants train every tower at
from-scratch rates; `pi0` keeps the paper's fine-tuning recipe."""

import pytest

from configs import base, stage1, stage2, stage3
from sketcher_jax.models import get_model_config

REASONING_TOKENS = 340  # the longest templated reasoning sample of the MJX suite, with margin


@pytest.mark.parametrize("variant", base.FROM_SCRATCH)
def test_from_scratch_variants_train_everything(variant):
    c = stage3.get_config(variant)
    assert tuple(c.optimizer.frozen) == ()  # a random ViT frozen at init cannot ground anything
    assert min(c.optimizer.lr.values()) >= 1e-4
    assert c.optimizer.schedule == "cosine"
    for stage in (stage1, stage2):  # the reasoning-only stages keep the from-scratch vision rate
        s = stage.get_config(variant)
        assert s.optimizer.lr.vision == c.optimizer.lr.vision and "vision" not in s.optimizer.frozen


def test_pi0_keeps_the_papers_recipe():
    c = stage3.get_config("pi0")
    assert tuple(c.optimizer.frozen) == ("vision",)
    assert (c.optimizer.lr.llm, c.optimizer.lr.expert) == (1e-5, 1e-4)
    assert c.optimizer.schedule == "constant"


@pytest.mark.parametrize("variant", base.VARIANTS)
def test_policy_sees_pose_not_velocities(variant):
    c = stage3.get_config(variant)
    assert c.data.state_dims == 6 and c.data.delta_action_dims == 4


@pytest.mark.parametrize("variant", ["small", "mini", "tiny"])
def test_sequence_fits_the_reasoning(variant):
    c, m = stage3.get_config(variant), get_model_config(variant)
    assert c.data.max_len - m.image_tokens >= REASONING_TOKENS
