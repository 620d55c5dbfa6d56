"""Stage corpora: stage-1 samples from annotated episodes, the TFDS-format text corpus, text samples in
the model's sample layout, and the per-stage datasets (1: text corpora, 2: reasoning only, 3: mixed)."""

from __future__ import annotations

import dataclasses
import os

import cv2
import numpy as np
import pytest

from sketcher_jax.data import DatasetError, PipelineConfig, SampleBuilder, corpora, write_dataset
from sketcher_jax.data.corpora import CorpusReader, TextSampleBuilder, build_corpus, stage1_samples
from sketcher_jax.data.llava import TextSample, write_llava
from sketcher_jax.text.sequence import SequenceTooLongError
from tests.data import _synthetic as S


@pytest.fixture(scope="module")
def episodes_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("corpora") / "eps"
    write_dataset(path, [S.episode(i) for i in range(3)])
    return path


@pytest.fixture(scope="module")
def config(sample_config):
    return PipelineConfig(
        batch_size=4, samples=sample_config, seed=3, num_threads=2, shard_index=0, shard_count=1
    )


def test_stage1_samples_follow_the_annotation():
    ep = S.episode(0)
    samples = stage1_samples(ep, image_size=16)  # 32 px episode -> coordinates halve
    kinds = [s.kind for s in samples]
    assert kinds.count("grounding") == 2 and kinds.count("pointing") == 4 and kinds.count("temporal") == 3
    assert kinds.count("spatial") == 4
    box = [s for s in samples if s.kind == "grounding"][0]
    x1, y1, x2, y2 = S.gt_sketch(0).boxes[0]
    assert box.target == f"[{x1 / 2:g}, {y1 / 2:g}, {x2 / 2:g}, {y2 / 2:g}]"
    assert "move the red cube" in box.prompt and box.images[0].shape == (16, 16, 3)
    moves = [s.target for s in samples if s.prompt.startswith("In the image, which way")]
    assert moves == ["right", "left"]  # PATHS: object 0 moves right, object 1 left
    nxt = [s for s in samples if s.prompt.endswith("What should be done next?")]
    assert [s.target for s in nxt] == ["move the red cube", "move the blue bowl"]
    assert nxt[1].history == ("move the red cube",)
    assert stage1_samples(S.episode(0, annotated=False)) == []


def test_stage1_asks_for_the_reference_object_of_a_two_box_sketch():
    """A sketch's second box (the object the goal is placed against) gets a grounding question of its own."""
    ep = S.episode(0)
    first = ep.annotation.subtasks[0]
    sk = S.gt_sketch(0)
    two = dataclasses.replace(sk, boxes=(*sk.boxes, (20.0, 4.0, 26.0, 10.0)))
    subs = (dataclasses.replace(first, sketch=two.to_json()), *ep.annotation.subtasks[1:])
    ep = ep.replace(annotation=dataclasses.replace(ep.annotation, subtasks=subs))
    boxes = [s for s in stage1_samples(ep, image_size=16) if s.kind == "grounding"]
    assert len(boxes) == 3 and [b.target for b in boxes[:2]][1] == "[10, 2, 13, 5]"
    assert boxes[1].prompt.startswith("Locate the object the goal is placed against for: move the red cube.")
    assert boxes[0].prompt.startswith("Locate the object to move for: move the red cube.")


def test_corpus_round_trip(tmp_path):
    img = np.arange(5 * 7 * 3, dtype=np.uint8).reshape(5, 7, 3)
    path_img = tmp_path / "x.png"
    cv2.imwrite(str(path_img), np.full((4, 4), 9, np.uint8))  # grayscale file -> 3 channels
    samples = [
        TextSample("q1", "a1", images=(img,), kind="pointing", source="s#1"),
        TextSample("q2", "a2", images=(str(path_img), img), history=("h1", "h2")),
        TextSample("q3", "a3"),
    ]
    counts = build_corpus(tmp_path / "c", samples, samples_per_shard=2)
    assert counts == {"pointing": 1, "vqa": 2, "total": 3}
    r = CorpusReader(tmp_path / "c")
    assert len(r) == 3 and r.counts() == counts
    a, b, c = r[0], r[1], r[2]
    np.testing.assert_array_equal(a.images[0], img)
    assert (a.prompt, a.target, a.kind, a.source) == ("q1", "a1", "pointing", "s#1")
    assert b.history == ("h1", "h2") and b.images[0].shape == (4, 4, 3) and (b.images[0] == 9).all()
    assert c.images == () and c.history == ()
    with pytest.raises(FileExistsError):
        build_corpus(tmp_path / "c", samples)
    with pytest.raises(DatasetError, match=r"sample 1 \(vqa\): empty target"):
        build_corpus(tmp_path / "d", [samples[0], TextSample("q", " ")])
    assert not (tmp_path / "d").exists() and sorted(os.listdir(tmp_path)) == ["c", "x.png"]
    with pytest.raises(DatasetError, match="no text corpus"):
        CorpusReader(tmp_path)


def test_text_samples_have_the_sample_layout(sequences, sample_config):
    ep = S.episode(0)
    ref = SampleBuilder(sequences, sample_config).reasoning(ep, 0)
    tb = TextSampleBuilder(sequences, sample_config)
    s = tb(TextSample("Point to the cube.", "(3, 4)", images=(ep.base_rgb[0],)), index=5)
    assert s.keys() == ref.keys()
    for k in ref:
        assert s[k].shape == ref[k].shape and s[k].dtype == ref[k].dtype, k
    assert s["image_mask"].tolist() == [True, False, False] and not s["sketch_valid"] and not s["is_action"]
    assert not s["action_mask"].any() and int(s["episode"]) == 5
    text = sequences.tokenizer.decode(s["tokens"][s["loss_mask"]].tolist())
    assert "(3, 4)" in text
    with pytest.raises(SequenceTooLongError, match=r"text sample long#1 \(vqa\): sequence too long"):
        tb(TextSample("q", "word " * 2000, source="long#1"))
    with pytest.raises(ValueError, match="image_size"):
        TextSampleBuilder(sequences, dataclasses.replace(sample_config, image_size=None))


def test_stage_datasets(episodes_dir, sequences, config, tmp_path):
    cache = tmp_path / "cache"
    (tmp_path / "img").mkdir()
    cv2.imwrite(str(tmp_path / "img" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    llava = tmp_path / "extra.json"
    conv = [{"from": "human", "value": "<image> Where?"}, {"from": "gpt", "value": "Here."}]
    write_llava(llava, [{"id": str(i), "image": "img/a.png", "conversations": conv} for i in range(5)])

    ds1, n1 = corpora.stage_dataset(1, episodes_dir, sequences, config, corpora=[llava], cache_dir=cache)
    assert n1 == 3 * 13 + 5  # 13 stage-1 samples per synthetic episode + 5 LLaVA answers
    assert len(os.listdir(cache)) == 2  # stage-1 corpus + converted LLaVA file, cached
    it = iter(ds1)
    b = [next(it) for _ in range(12)]  # 48 samples > one epoch: every sample seen
    assert not any(x["is_action"].any() for x in b)
    ids = np.concatenate([x["episode"] for x in b])
    assert set(ids[: n1 - 4].tolist()) <= set(range(n1)) and len(set(ids[:44].tolist())) == 44
    _, again = corpora.stage_dataset(1, episodes_dir, sequences, config, corpora=[llava], cache_dir=cache)
    assert again == n1 and len(os.listdir(cache)) == 2  # reused

    ds2, n2 = corpora.stage_dataset(2, episodes_dir, sequences, config)
    assert n2 == 3 * 3  # two subtask starts + one scene change per episode
    b2 = next(iter(ds2))
    assert not b2["is_action"].any() and b2["loss_mask"].sum(1).min() > 1

    ds3, n3 = corpora.stage_dataset(3, episodes_dir, sequences, config)
    assert n3 == 3 * (3 + S.T)
    assert next(iter(ds3))["is_action"].tolist() == [False, True, False, True]
    with pytest.raises(ValueError, match="stage must be"):
        corpora.stage_dataset(4, episodes_dir, sequences, config)


def test_stage1_corpus_built_ahead_is_the_one_stage1_reads(episodes_dir, sequences, config, tmp_path):
    from configs.stage1 import get_config
    from train.input import corpus_cache, stage1_corpus

    cfg = get_config("tiny")
    cfg.data.path, cfg.data.cache_dir = str(episodes_dir), str(tmp_path)
    built = stage1_corpus(cfg, config.samples.image_size)  # what gpu_a2b.sh runs beside stage 0
    assert built.parent == corpus_cache(cfg) and (built / "dataset_info.json").is_file()
    _, n = corpora.stage_dataset(1, episodes_dir, sequences, config, cache_dir=corpus_cache(cfg))
    assert n == 3 * 13 and os.listdir(corpus_cache(cfg)) == [built.name]  # read, not built again


def test_text_dataset_restore_exact(episodes_dir, sequences, config, tmp_path):
    corpora.build_stage1_corpus(episodes_dir, tmp_path / "s1", image_size=16)
    ds = corpora.text_dataset([tmp_path / "s1"], sequences, config)
    it = iter(ds)
    next(it)
    state = it.get_state()
    want = [next(it) for _ in range(3)]
    restored = iter(corpora.text_dataset([tmp_path / "s1"], sequences, config))
    restored.set_state(state)
    for w in want:
        got = next(restored)
        for k in w:
            np.testing.assert_array_equal(got[k], w[k], err_msg=k)


def test_stage3_replays_the_stage1_corpus_in_the_reasoning_part(episodes_dir, sequences, config, tmp_path):
    """`replay_share`: about that share of every reasoning part is stage-1 corpus samples (one image,
    no wrist view), the action parts have none, and the stream is deterministic and restores exactly."""
    cfg = dataclasses.replace(config, batch_size=8, action_text_len=64, replay_share=0.5)

    def stream():
        ds, _ = corpora.stage_dataset(3, episodes_dir, sequences, cfg, cache_dir=tmp_path / "cache")
        return iter(ds)

    it = stream()
    batches = [next(it) for _ in range(12)]
    replayed = [~b["image_mask"][:, 1] for b in batches]  # text samples fill image slot 0 only
    assert all(b["is_action"].all() and not r.any() for b, r in zip(batches[1::2], replayed[1::2]))
    share = np.concatenate(replayed[::2]).mean()
    assert 0.3 <= share <= 0.7 and all(not b["is_action"].any() for b in batches[::2])
    replay_rows = np.concatenate([b["loss_mask"][r] for b, r in zip(batches[::2], replayed[::2])])
    assert replay_rows.sum(1).min() > 1  # each replayed sample has its answer as target
    restored = stream()
    for _ in range(5):
        next(restored)
    state = restored.get_state()
    again = stream()
    again.set_state(state)
    for want in batches[5:]:
        got = next(again)
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    with pytest.raises(ValueError, match="needs action_text_len"):
        dataclasses.replace(config, replay_share=0.5)
    with pytest.raises(ValueError, match="replay_share must be in"):
        dataclasses.replace(cfg, replay_share=1.0)


def test_stage3_without_mode_balance_mixes_the_natural_proportions(episodes_dir, sequences, config):
    natural = dataclasses.replace(config, reasoning_weight=None)  # data.mode_balanced=False
    ds, n = corpora.stage_dataset(3, episodes_dir, sequences, natural)
    batches = [b for _, b in zip(range(8), iter(ds))]
    share = np.concatenate([b["is_action"] for b in batches]).mean()
    assert n == 3 * (3 + S.T) and share > 0.5  # action samples outnumber the reasoning ones
