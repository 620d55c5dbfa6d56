"""Norm stats, normalize/unnormalize inverses, and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sketcher_jax.data import EpisodeReader, compute_stats, normalize, unnormalize, write_dataset
from sketcher_jax.data.normalize import StatsAccumulator, load_norm_stats, main
from tests.data import _synthetic as S


def test_stats_match_numpy():
    eps = [S.episode(i) for i in range(3)]
    stats = compute_stats(eps)
    x = np.concatenate([e.state for e in eps]).astype(np.float64)
    np.testing.assert_allclose(stats.state.mean, x.mean(0), atol=1e-9)
    np.testing.assert_allclose(stats.state.std, x.std(0), atol=1e-6)
    np.testing.assert_allclose(stats.state.q01, np.quantile(x, 0.01, axis=0))
    np.testing.assert_allclose(stats.state.q99, np.quantile(x, 0.99, axis=0))
    assert stats.state.count == 3 * S.T
    # beyond max_rows the quantiles come from a seeded uniform subsample: close, and deterministic
    acc = StatsAccumulator(max_rows=2000, seed=1)
    rng = np.random.default_rng(0)
    for _ in range(10):
        acc.add(rng.normal(size=(1000, 2)), rng.uniform(size=(1000, 3)))
    sub = acc.result()
    assert sub.action.count == 10_000
    np.testing.assert_allclose(sub.action.q01, 0.01, atol=0.01)
    np.testing.assert_allclose(sub.action.q99, 0.99, atol=0.01)


@pytest.mark.parametrize("mode", ["quantile", "zscore"])
def test_inverse(mode):
    eps = [S.episode(i) for i in range(2)]
    stats = compute_stats(eps).state
    x = np.concatenate([e.state for e in eps])
    y = normalize(x, stats, mode)
    assert y.dtype == np.float32
    np.testing.assert_allclose(unnormalize(y, stats, mode), x, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(y[:, -1], x[:, -1])  # constant dim passes through
    if mode == "quantile":
        inside = (y[:, :-1] >= -1) & (y[:, :-1] <= 1)
        assert 0.95 < inside.mean() < 1.0
    else:
        np.testing.assert_allclose(y[:, :-1].mean(0), 0, atol=1e-5)
        np.testing.assert_allclose(y[:, :-1].std(0), 1, atol=1e-4)
    padded = np.concatenate([x, np.full((len(x), 3), 7.0, np.float32)], 1)  # padded dims untouched
    np.testing.assert_array_equal(normalize(padded, stats, mode)[:, -3:], 7.0)
    with pytest.raises(ValueError):
        normalize(x[:, :2], stats, mode)
    with pytest.raises(ValueError):
        normalize(x, stats, "minmax")


def test_cli(tmp_path, capsys):
    path = tmp_path / "ds"
    write_dataset(path, [S.episode(i) for i in range(2)], norm_stats=False)
    assert not (path / "norm_stats.json").exists() and EpisodeReader(path).norm_stats() is None
    main(["--data", str(path)])
    assert "wrote" in capsys.readouterr().out
    stats = load_norm_stats(path / "norm_stats.json")
    ref = compute_stats(EpisodeReader(path))
    np.testing.assert_allclose(stats.action.q99, ref.action.q99)
    assert json.loads((path / "norm_stats.json").read_text())["state"]["count"] == 2 * S.T
    np.testing.assert_allclose(EpisodeReader(path).norm_stats().state.mean, ref.state.mean)
