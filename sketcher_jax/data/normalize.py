"""Per-dimension state/action statistics and (un)normalisation.

Modes (`normalize(x, stats, mode)`):
  "quantile": x -> 2 (x - q01) / (q99 - q01) - 1, so the central 98 % of each dim lands in [-1, 1]
              (robust to outliers and the pi0 default). Values are NOT clipped, so it is invertible.
  "zscore":   x -> (x - mean) / std.
Dims whose scale is degenerate (q99 - q01 or std below `eps`, e.g. a constant dim) pass through
unchanged in both directions, so `unnormalize(normalize(x)) == x` up to float rounding on every dim.
Arrays may have more trailing dims than the stats (extra, padded dims pass through unchanged) but
not fewer leading ones: stats apply to the last axis.

CLI: `python -m sketcher_jax.data.normalize --data DIR` computes the statistics over every episode of
the dataset at DIR and writes DIR/norm_stats.json (atomically).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from collections.abc import Mapping
from typing import Literal

import numpy as np

Mode = Literal["quantile", "zscore"]
MODES = ("quantile", "zscore")
EPS = 1e-6


@dataclasses.dataclass(frozen=True, eq=False)
class DimStats:
    """Statistics of one D-dim quantity: mean, std, q01, q99 all f64[D]; count = number of rows."""

    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray
    count: int

    def to_dict(self) -> dict:
        return {
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "q01": self.q01.tolist(),
            "q99": self.q99.tolist(),
            "count": int(self.count),
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> DimStats:
        arr = {k: np.asarray(d[k], np.float64) for k in ("mean", "std", "q01", "q99")}
        return cls(**arr, count=int(d.get("count", 0)))

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])


@dataclasses.dataclass(frozen=True, eq=False)
class NormStats:
    """Statistics of the state and the action of a dataset."""

    state: DimStats
    action: DimStats

    def to_dict(self) -> dict:
        return {"state": self.state.to_dict(), "action": self.action.to_dict()}

    @classmethod
    def from_dict(cls, d: Mapping) -> NormStats:
        return cls(state=DimStats.from_dict(d["state"]), action=DimStats.from_dict(d["action"]))


def load_norm_stats(path: str | os.PathLike) -> NormStats:
    with open(path) as f:
        return NormStats.from_dict(json.load(f))


def save_norm_stats(stats: NormStats, path: str | os.PathLike) -> None:
    from sketcher_jax.data.episodes import _write_json

    _write_json(os.fspath(path), stats.to_dict())


class _Running:
    """Exact mean/std (f64 sums) and quantiles over a seeded uniform reservoir of at most `max_rows`."""

    def __init__(self, max_rows: int, rng: np.random.Generator):
        self.max_rows, self.rng = max_rows, rng
        self.n, self.s, self.s2 = 0, None, None
        self.reservoir: np.ndarray | None = None

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64)
        x = x.reshape(int(np.prod(x.shape[:-1])), x.shape[-1])  # also for 0 dims (a policy without state)
        if self.s is None:
            self.s, self.s2 = np.zeros(x.shape[1]), np.zeros(x.shape[1])
            self.reservoir = np.zeros((0, x.shape[1]))
        if x.shape[1] != self.s.shape[0]:
            raise ValueError(f"dimension changed from {self.s.shape[0]} to {x.shape[1]}")
        # mean-centred sums would be more stable; f64 is plenty for robot states/actions
        self.s += x.sum(0)
        self.s2 += (x * x).sum(0)
        # Reservoir sampling (algorithm R, vectorised): row j (global index n + k) replaces a random
        # slot with probability max_rows / (n + k + 1).
        free = max(0, self.max_rows - self.reservoir.shape[0])
        self.reservoir = np.concatenate([self.reservoir, x[:free]])
        rest = x[free:]
        if len(rest):
            gidx = self.n + free + np.arange(len(rest))
            slot = (self.rng.random(len(rest)) * (gidx + 1)).astype(np.int64)
            keep = slot < self.max_rows
            for row, sl in zip(rest[keep], slot[keep], strict=True):
                self.reservoir[sl] = row
        self.n += x.shape[0]

    def result(self) -> DimStats:
        if self.n == 0:
            raise ValueError("no rows to compute statistics from")
        mean = self.s / self.n
        var = np.maximum(self.s2 / self.n - mean * mean, 0.0)
        q01, q99 = np.quantile(self.reservoir, [0.01, 0.99], axis=0)
        return DimStats(mean=mean, std=np.sqrt(var), q01=q01, q99=q99, count=self.n)


class StatsAccumulator:
    """Accumulates state and action rows episode by episode; `result()` gives the `NormStats`.
    Quantiles are exact up to `max_rows` rows per quantity, over a seeded uniform subsample beyond."""

    def __init__(self, max_rows: int = 1_000_000, seed: int = 0):
        rng = np.random.default_rng(seed)
        self._state = _Running(max_rows, rng)
        self._action = _Running(max_rows, rng)

    def add(self, state: np.ndarray, action: np.ndarray) -> None:
        self._state.add(state)
        self._action.add(action)

    def result(self) -> NormStats:
        return NormStats(state=self._state.result(), action=self._action.result())


def compute_stats(episodes, *, max_rows: int = 1_000_000, seed: int = 0) -> NormStats:
    """`NormStats` over an iterable of `Episode`s (e.g. an `EpisodeReader`)."""
    acc = StatsAccumulator(max_rows, seed)
    for ep in episodes:
        acc.add(ep.state, ep.action)
    return acc.result()


def _affine(stats: DimStats, mode: Mode, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """(offset, scale) f64[D] with normalised = (x - offset) / scale; degenerate dims get (0, 1)."""
    if mode == "quantile":
        offset, scale = (stats.q99 + stats.q01) / 2, (stats.q99 - stats.q01) / 2
    elif mode == "zscore":
        offset, scale = stats.mean, stats.std
    else:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    bad = ~(scale > eps)
    return np.where(bad, 0.0, offset), np.where(bad, 1.0, scale)


def _apply(x: np.ndarray, stats: DimStats, mode: Mode, eps: float, inverse: bool) -> np.ndarray:
    x = np.asarray(x)
    D = stats.dim
    if x.shape[-1] < D:
        raise ValueError(f"array has {x.shape[-1]} dims in its last axis, the stats have {D}")
    offset, scale = _affine(stats, mode, eps)
    pad = x.shape[-1] - D
    offset = np.concatenate([offset, np.zeros(pad)])
    scale = np.concatenate([scale, np.ones(pad)])
    dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.float32
    y = x * scale + offset if inverse else (x - offset) / scale
    return y.astype(dtype)


def normalize(x: np.ndarray, stats: DimStats, mode: Mode = "quantile", *, eps: float = EPS) -> np.ndarray:
    """x[..., D(+pad)] normalised per last-axis dim (see the module docstring); keeps float dtype."""
    return _apply(x, stats, mode, eps, inverse=False)


def unnormalize(x: np.ndarray, stats: DimStats, mode: Mode = "quantile", *, eps: float = EPS) -> np.ndarray:
    """Inverse of `normalize` (same `mode` and `eps`)."""
    return _apply(x, stats, mode, eps, inverse=True)


def main(argv: list[str] | None = None) -> None:
    from sketcher_jax.data.episodes import NORM_STATS_FILE, EpisodeReader

    p = argparse.ArgumentParser(description="Compute state/action norm stats of an episode dataset.")
    p.add_argument("--data", required=True, help="dataset directory (written by write_dataset)")
    p.add_argument("--max-rows", type=int, default=1_000_000, help="rows kept for the quantiles")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    reader = EpisodeReader(args.data)
    stats = compute_stats(reader, max_rows=args.max_rows, seed=args.seed)
    out = os.path.join(reader.path, NORM_STATS_FILE)
    save_norm_stats(stats, out)
    print(
        f"wrote {out}: state dim {stats.state.dim}, action dim {stats.action.dim}, {stats.state.count} rows"
    )


if __name__ == "__main__":
    main()
