"""grain pipeline: eq. 1 mode balance, determinism, exact iterator restore, workers, device_put."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from sketcher_jax.data import (
    PipelineConfig,
    TrimText,
    device_put,
    make_dataset,
    measure_throughput,
    mode_balanced,
    mode_split,
    write_dataset,
)
from sketcher_jax.sharding import make_mesh
from tests.data import _synthetic as S


def test_mode_balanced_frequencies():
    """|D_R| = 10, |D_A| = 1000: each reasoning sample drawn with p = 1/20, each action one with 1/2000."""
    n_r, n_a, draws = 10, 1000, 100_000
    ds = mode_balanced([("r", i) for i in range(n_r)], [("a", i) for i in range(n_a)], seed=0)
    items = [ds[i] for i in range(draws)]
    r = np.bincount([i for m, i in items if m == "r"], minlength=n_r) / draws
    a = np.bincount([i for m, i in items if m == "a"], minlength=n_a) / draws
    assert abs(r.sum() - 0.5) < 0.01 and abs(a.sum() - 0.5) < 0.01
    np.testing.assert_allclose(r, 1 / (2 * n_r), rtol=0.03)
    np.testing.assert_allclose(a, 1 / (2 * n_a), rtol=0.03)
    # within a window that is not a whole number of epochs, too
    window = items[12_345 : 12_345 + 20_000]
    assert abs(np.mean([m == "r" for m, _ in window]) - 0.5) < 0.01
    # shuffled, reshuffled each epoch, seeded
    first = [i for m, i in items[: 2 * n_a] if m == "a"]
    second = [i for m, i in items[2 * n_a : 4 * n_a] if m == "a"]
    assert sorted(first) == list(range(n_a)) and first != sorted(first) and first != second
    again = mode_balanced([("r", i) for i in range(n_r)], [("a", i) for i in range(n_a)], seed=0)
    other = mode_balanced([("r", i) for i in range(n_r)], [("a", i) for i in range(n_a)], seed=1)
    assert [again[i] for i in range(500)] == items[:500] != [other[i] for i in range(500)]
    assert [ds[i][0] for i in range(500)] == ["r", "a"] * 250  # 3:1 weights below
    skewed = mode_balanced(list(range(5)), list(range(5, 10)), seed=0, reasoning_weight=0.75)
    assert np.mean([skewed[i] < 5 for i in range(4000)]) == pytest.approx(0.75, abs=0.01)
    natural = mode_balanced(list(range(10)), list(range(10, 100)), seed=0, reasoning_weight=None)
    assert np.mean([natural[i] < 10 for i in range(4000)]) == pytest.approx(0.1, abs=0.01)  # unbalanced
    only_action = mode_balanced([], list(range(7)), seed=0)
    assert sorted(only_action[i] for i in range(7)) == list(range(7))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("pipe") / "ds"
    write_dataset(path, [S.episode(i, annotated=i != 2) for i in range(4)])
    return path


@pytest.fixture(scope="module")
def config(sample_config):
    return PipelineConfig(batch_size=4, samples=sample_config, seed=7, num_threads=2)


def take(it, n):
    return [next(it) for _ in range(n)]


def same(xs, ys):
    return len(xs) == len(ys) and all(
        x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x) for x, y in zip(xs, ys)
    )


def test_batches_and_determinism(dataset, sequences, config):
    it = iter(make_dataset(dataset, sequences, config))
    batches = take(it, 6)
    b = batches[0]
    assert b["images"].shape == (4, 3, 16, 16, 3) and b["tokens"].shape == (4, 320)
    assert b["actions"].shape == (4, 4, 8) and b["state"].dtype == np.float32
    assert all(int(x["is_action"].sum()) == 2 for x in batches)  # 50/50 in every batch
    steps = np.concatenate([x["step"][~x["is_action"]] for x in batches])
    assert set(steps.tolist()) <= {0, 13, 20}
    assert not np.isin(np.concatenate([x["episode"][~x["is_action"]] for x in batches]), [2]).any()
    assert np.abs(b["state"][b["is_action"]][:, :4]).max() < 5  # normalised with the dataset's stats
    assert same(batches, take(iter(make_dataset(dataset, sequences, config)), 6))
    other = take(iter(make_dataset(dataset, sequences, dataclasses.replace(config, seed=8))), 6)
    assert not same(batches, other)
    # the stream does not depend on the number of reading threads
    assert same(
        batches, take(iter(make_dataset(dataset, sequences, dataclasses.replace(config, num_threads=1))), 6)
    )


def test_action_text_len_splits_every_batch_by_mode_and_cuts_only_padding(dataset, sequences, config):
    """data.action_text_len: every batch comes as a reasoning part (`mode_split`: w of it, the full text
    length) followed by an action part (the rest, the first K text tokens: all of their valid ones)."""
    K = 64
    trimmed = take(iter(make_dataset(dataset, sequences, dataclasses.replace(config, action_text_len=K))), 8)
    n_r, n_a = mode_split(config.batch_size, config.reasoning_weight)
    assert (n_r, n_a) == (2, 2)
    for i, b in enumerate(trimmed):  # R, A, R, A, ...
        is_action = i % 2 == 1
        assert (b["is_action"] == is_action).all()
        assert b["tokens"].shape == ((n_a, K) if is_action else (n_r, 320))
        assert all(b[k].shape == b["tokens"].shape for k in ("input_mask", "ar_mask", "loss_mask"))
    # only padding goes: in the mixed full-length stream, action rows hold nothing past K
    mixed = next(iter(make_dataset(dataset, sequences, config)))
    rows = {k: v[mixed["is_action"]] for k, v in mixed.items()}
    assert rows["input_mask"].any(axis=1).all() and not rows["input_mask"][:, K:].any()
    cut = TrimText(K).map(rows)
    np.testing.assert_array_equal(cut["tokens"], rows["tokens"][:, :K])
    np.testing.assert_array_equal(cut["images"], rows["images"])
    with pytest.raises(ValueError, match="data.action_text_len=8"):
        TrimText(8).map(rows)
    assert len({b["tokens"].tobytes() for b in trimmed}) == 8
    # deterministic and restorable like the mixed stream
    cfg = dataclasses.replace(config, action_text_len=K)
    it = iter(make_dataset(dataset, sequences, cfg))
    assert same(take(it, 3), trimmed[:3])
    state = it.get_state()
    restored = iter(make_dataset(dataset, sequences, cfg))
    restored.set_state(state)
    assert same(take(restored, 5), trimmed[3:])
    with pytest.raises(ValueError, match="action_text_len"):
        dataclasses.replace(config, action_text_len=-1)


def test_mode_split_rounds_the_share_to_whole_device_multiples():
    assert mode_split(16, 0.1) == (2, 14)
    assert mode_split(16, 0.25) == (4, 12)
    assert mode_split(16, 0.1, multiple=8) == (8, 8)  # each part at least one multiple
    assert mode_split(32, 0.25, multiple=8) == (8, 24)
    assert mode_split(4, 0.99) == (3, 1)
    with pytest.raises(ValueError, match="a multiple of 8, at least 16"):
        mode_split(8, 0.5, multiple=8)


def test_restore_exact(dataset, sequences, config):
    it = iter(make_dataset(dataset, sequences, config))
    take(it, 3)
    state = it.get_state()
    expected = take(it, 4)
    restored = iter(make_dataset(dataset, sequences, config))
    restored.set_state(state)
    assert same(take(restored, 4), expected)


def test_workers_restore_and_match(dataset, sequences, config):
    """Worker processes give the same stream as none, and their iterator state restores exactly."""
    cfg = dataclasses.replace(config, num_workers=2)
    plain = take(iter(make_dataset(dataset, sequences, config)), 6)
    it = iter(make_dataset(dataset, sequences, cfg))
    try:
        first = take(it, 3)
        state = it.get_state()
        rest = [{k: np.array(v) for k, v in b.items()} for b in take(it, 3)]
    finally:
        it.close()
    assert same([{k: np.array(v) for k, v in b.items()} for b in first] + rest, plain)
    it = iter(make_dataset(dataset, sequences, cfg))
    try:
        it.set_state(state)
        assert same([{k: np.array(v) for k, v in b.items()} for b in take(it, 3)], rest)
    finally:
        it.close()


def test_mode_balanced_shards():
    """Each shard follows the single-process mode pattern (eq. 1 per process), and over whole mixing
    periods the shards together draw exactly the single-process samples -- also for set sizes that the
    shard count does not divide and for 3:1 weights (a period of 4)."""
    rs, acts = [("r", i) for i in range(7)], [("a", i) for i in range(11)]
    for w, period in ((0.5, 2), (0.75, 4)):
        full = mode_balanced(rs, acts, seed=3, reasoning_weight=w)
        pattern = [full[i][0] for i in range(12 * period)]
        assert pattern.count("r") == w * len(pattern)  # exact in every whole period
        for count in (2, 3):
            shards = [
                mode_balanced(rs, acts, seed=3, reasoning_weight=w, shard_index=i, shard_count=count)
                for i in range(count)
            ]
            n = 12 * period  # several epochs of both sets
            items = [[s[j] for j in range(n)] for s in shards]
            assert all([m for m, _ in x] == pattern for x in items)
            union = sorted(x for part in items for x in part)
            assert union == sorted(full[j] for j in range(count * n))
    with pytest.raises(ValueError, match="shard_index"):
        mode_balanced(rs, acts, seed=0, shard_index=2, shard_count=2)
    only_action = [mode_balanced([], acts, seed=0, shard_index=i, shard_count=2) for i in range(2)]
    assert sorted([only_action[0][j] for j in range(11)] + [only_action[1][j] for j in range(11)]) == sorted(
        mode_balanced([], acts, seed=0)[j] for j in range(22)
    )


def test_shards_balanced_and_union(dataset, sequences, config):
    """shard_count=2: both processes' batches are 50/50 (eq. 1), and the union of their batch i is the
    single-process batch i of twice the size (so together they draw the single-process samples)."""
    ids = lambda b: sorted(zip(b["episode"].tolist(), b["step"].tolist(), b["is_action"].tolist()))  # noqa: E731
    n = 3
    full = take(iter(make_dataset(dataset, sequences, dataclasses.replace(config, batch_size=8))), n)
    parts = [
        take(
            iter(make_dataset(dataset, sequences, dataclasses.replace(config, shard_index=i, shard_count=2))),
            n,
        )
        for i in range(2)
    ]
    for part in parts:
        assert all(int(b["is_action"].sum()) == 2 for b in part)  # old element-wise split: 0 or 4
    for i in range(n):
        assert ids(parts[0][i]) != ids(parts[1][i])
        assert sorted(ids(parts[0][i]) + ids(parts[1][i])) == ids(full[i])
    # deterministic per (seed, index): a rebuilt shard gives the same batches
    again = make_dataset(dataset, sequences, dataclasses.replace(config, shard_index=1, shard_count=2))
    assert same(take(iter(again), n), parts[1])


def test_device_put_and_throughput(dataset, sequences, config):
    mesh = make_mesh(data=4, fsdp=2, devices=jax.devices()[:8])
    batch = next(iter(make_dataset(dataset, sequences, dataclasses.replace(config, batch_size=8))))
    placed = device_put(batch, mesh)
    assert placed["images"].sharding.spec[0] == ("data", "fsdp")
    assert len(placed["tokens"].addressable_shards) == 8
    np.testing.assert_array_equal(np.asarray(placed["tokens"]), batch["tokens"])
    rates = measure_throughput(
        lambda n: make_dataset(dataset, sequences, dataclasses.replace(config, num_workers=n)),
        workers=(0,),
        num_batches=3,
        warmup=1,
    )
    assert set(rates) == {0} and rates[0] > 0
