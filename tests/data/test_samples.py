"""Reasoning / action sample construction: prefixes, targets, chunk masks, sketch sharing."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from sketcher_jax.data import SampleBuilder, model_batch, sample_refs, sketch_arrays
from sketcher_jax.data.samples import SKETCH_PREFIX
from sketcher_jax.sketch import from_arrays, parse
from sketcher_jax.text import parse_reasoning
from tests.data import _synthetic as S
from tests.data.conftest import TEXT_LEN, H


@pytest.fixture(scope="module")
def built(sequences, sample_config):
    ep = S.episode()
    builder = SampleBuilder(sequences, sample_config)
    return ep, builder, *builder.episode_samples(ep)


def prompt(tokenizer, sample):
    """(prefix text, suffix ids) of a sample."""
    tok = sample["tokens"][sample["input_mask"]]
    n_prefix = int((~sample["ar_mask"][sample["input_mask"]]).sum())
    return tokenizer.decode(tok[:n_prefix]), tok[n_prefix:]


def sketch_of(sample):
    return from_arrays(sketch_arrays(sample))


def test_keys_and_shapes(built):
    _, _, reasoning, action = built
    for s in (reasoning[0], action[0]):
        assert s["images"].shape == (3, 16, 16, 3) and s["images"].dtype == np.uint8
        assert s["tokens"].shape == (TEXT_LEN,) and s["tokens"].dtype == np.int32
        assert s["state"].shape == (8,) and s["actions"].shape == (H, 8) and s["action_mask"].shape == (H, 8)
        assert s[SKETCH_PREFIX + "boxes"].shape == (4, 4)
        assert s["sketch/image_size"].tolist() == [S.SIZE, S.SIZE]
    assert {k for k in reasoning[0]} == {k for k in action[0]}


def test_reasoning_samples(built, tokenizer):
    ep, _, reasoning, _ = built
    assert [int(s["step"]) for s in reasoning] == [0, 13, 20]  # 2 subtask starts + 1 scene change
    subs = ep.annotation.subtasks
    plans = [(0, None, [], False), (1, subs[0].text, [], True), (1, subs[1].text, [subs[0].text], True)]
    for s, (j, current, history, valid) in zip(reasoning, plans, strict=True):
        assert not s["is_action"] and not s["action_mask"].any() and not s["actions"].any()
        prefix, suffix = prompt(tokenizer, s)
        assert f"Subtask: {current or 'none'}" in prefix
        assert f"History: {'; '.join(history) or 'none'}" in prefix
        assert suffix[0] == tokenizer.bor_id and suffix[-1] == tokenizer.eor_id
        target = parse_reasoning(tokenizer.decode(suffix))
        assert target.subtask == subs[j].text and target.sketch == parse(subs[j].sketch)
        assert s["loss_mask"].sum() == len(suffix)
        # the sketch input is the agent's current one, never the target's
        assert bool(s["sketch_valid"]) == valid and bool(s["image_mask"][2]) == valid
        if valid:
            k = 0 if int(s["step"]) == 13 else 1
            assert sketch_of(s) == parse(subs[k].sketch)
        else:
            assert sketch_of(s).is_empty() and not s["images"][2].any()


def test_action_samples_and_chunks(built, tokenizer, sample_config):
    ep, _, _, action = built
    assert len(action) == ep.num_steps
    for t in (0, 10, ep.num_steps - 2, ep.num_steps - 1):
        s = action[t]
        assert s["is_action"] and int(s["step"]) == t
        n = min(H, ep.num_steps - t)
        np.testing.assert_array_equal(s["actions"][:n, :4], ep.action[t : t + n])
        assert s["action_mask"][:n, :4].all() and not s["action_mask"][n:].any()
        assert (
            not s["action_mask"][:, 4:].any() and not s["actions"][n:].any() and not s["actions"][:, 4:].any()
        )
        np.testing.assert_array_equal(s["state"][:5], ep.state[t])
        _, suffix = prompt(tokenizer, s)
        assert suffix.tolist() == [tokenizer.boa_id] and s["loss_mask"].sum() == 1
    prefix, _ = prompt(tokenizer, action[20])
    assert "History: move the red cube\nSubtask: move the blue bowl" in prefix


def test_sketch_shared_within_subtask(built):
    ep, _, _, action = built
    for k, (a, b) in enumerate(S.BOUNDS):
        sk = [sketch_of(action[t]) for t in range(a, b)]
        assert all(x == parse(ep.annotation.subtasks[k].sketch) for x in sk)
        refs = np.stack([action[t]["images"][2] for t in range(a, b)])
        assert (refs == refs[0]).all() and all(action[t]["sketch_valid"] for t in range(a, b))
        np.testing.assert_array_equal(refs[0], action[a]["images"][0])  # reference = base image at start
    assert sketch_of(action[0]) != sketch_of(action[S.BOUNDS[1][0]])
    assert not np.array_equal(action[20]["images"][2], action[20]["images"][0])


def test_unannotated_and_refs(sequences, sample_config):
    ep = S.episode(annotated=False)
    builder = SampleBuilder(sequences, sample_config)
    reasoning, action = builder.episode_samples(ep)
    assert reasoning == [] and not any(s["sketch_valid"] for s in action)
    with pytest.raises(ValueError, match="annotated"):
        builder.reasoning(ep, 0)
    r, a = sample_refs([{"num_steps": 3, "reasoning_steps": [0, 2]}, {"num_steps": 2, "reasoning_steps": []}])
    assert r.tolist() == [[0, 0, 0], [0, 2, 0]]
    assert a.tolist() == [[0, 0, 1], [0, 1, 1], [0, 2, 1], [1, 0, 1], [1, 1, 1]]


def test_model_batch_renders_sketch(built):
    _, _, reasoning, action = built
    batch = {k: np.stack([reasoning[0][k], action[3][k]]) for k in action[3]}
    mb = jax.jit(model_batch)(batch)
    assert mb.obs.images.shape == (2, 3, 16, 16, 3) and mb.obs.images.dtype == np.float32
    imgs = np.asarray(mb.obs.images)
    assert imgs.min() >= -1 and imgs.max() <= 1
    np.testing.assert_allclose(imgs[:, :2], batch["images"][:, :2] / 127.5 - 1, atol=1e-6)
    drawn = np.asarray(model_batch(batch, render_sketch=False).obs.images)
    assert np.array_equal(imgs[0, 2], drawn[0, 2])  # no sketch yet: untouched
    assert not np.array_equal(imgs[1, 2], drawn[1, 2])  # sketch drawn on the reference view
    assert mb.action_mask.shape == (2, H, 8) and mb.obs.image_mask.tolist() == [
        [True, True, False],
        [True] * 3,
    ]
