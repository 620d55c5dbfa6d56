"""What the policy sees of the robot state and what it predicts: the env <-> model-space transform.

Why: the MJX proprio (`mjx_envs.env.TabletopEnv._obs`) holds the pose, the joint velocities and the
last gripper command. Under the scripted expert the velocities and the command predict the next
chunk, so a model fed all 13 dims learns to extrapolate them and never looks at the images (measured
in issue 14: swapping the state moved the chunk by 85-104 mm, swapping the image by 0.5 mm). And with
absolute targets most of every chunk is "stay where you are", which the state alone predicts.
So the policy sees only the leading `state_dims` proprio dims (pose and fingers), and the leading
`delta_action_dims` action dims are expressed relative to the same state dims (openpi's delta
actions): the chunk is then the *displacement* to the target, which only the images and the sketch
can tell.

Both training (`SampleBuilder`) and inference (`agent.Policy`) go through `PolicyIO`; the norm stats
stored with a run are those of the model-space quantities (`policy_norm_stats`).
"""

from __future__ import annotations

import dataclasses
import functools
import os

import numpy as np

from sketcher_jax.data.normalize import NormStats, StatsAccumulator

# State dims `sketch_state` takes at the end of the padded state (model_inputs.sketch_state fills them).
SKETCH_STATE_DIMS = 6


@dataclasses.dataclass(frozen=True)
class PolicyIO:
    """Env <-> model-space state and actions.

    Attributes:
      state_dims: leading proprio dims the model sees (None: all).
      delta_action_dims: leading action dims predicted relative to state[:delta_action_dims]
        (0: absolute actions). Requires those action and state dims to mean the same quantity
        (MJX: x, y, z, yaw targets vs qpos x, y, z, yaw).
      sketch_state: the state's last dims also carry the current sketch's grasp point and goal
        (`model_inputs.sketch_state`, filled where the sketch is rendered, in training and the agent).
    """

    state_dims: int | None = None
    delta_action_dims: int = 0
    sketch_state: bool = False

    def __post_init__(self):
        if self.state_dims is not None and self.state_dims < 0:
            raise ValueError(f"state_dims must be >= 0 or None, got {self.state_dims}")
        if self.delta_action_dims < 0:
            raise ValueError(f"delta_action_dims must be >= 0, got {self.delta_action_dims}")

    @classmethod
    def from_config(cls, data_cfg) -> PolicyIO:
        """From a run's `data` config section (a ConfigDict or the dict of assets/config.json);
        runs from before these keys existed used the whole state and absolute actions."""
        get = data_cfg.get
        dims = get("state_dims", None)
        return cls(
            state_dims=None if dims is None or dims < 0 else int(dims),
            delta_action_dims=int(get("delta_action_dims", 0)),
            sketch_state=bool(get("sketch_state", False)),
        )

    @property
    def identity(self) -> bool:
        return self.state_dims is None and self.delta_action_dims == 0

    def state_room(self, width: int) -> int:
        """How many dims of a padded state of `width` the proprio may fill (the rest is the sketch's)."""
        return width - (SKETCH_STATE_DIMS if self.sketch_state else 0)

    def _check(self, proprio: np.ndarray, action_dim: int) -> None:
        d = self.delta_action_dims
        if d > proprio.shape[-1] or d > action_dim:
            raise ValueError(
                f"delta_action_dims={d} needs that many state and action dims; "
                f"got state {proprio.shape[-1]}, action {action_dim}"
            )
        if self.state_dims is not None and self.state_dims > proprio.shape[-1]:
            raise ValueError(f"state_dims={self.state_dims} but the state has {proprio.shape[-1]} dims")

    def state(self, proprio: np.ndarray) -> np.ndarray:
        """Env proprio f32[..., P] -> model state f32[..., state_dims]."""
        proprio = np.asarray(proprio, np.float32)
        self._check(proprio, self.delta_action_dims)
        return proprio if self.state_dims is None else proprio[..., : self.state_dims]

    def to_model(self, actions: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        """Env actions f32[..., H, A] taken from proprio f32[..., P] -> model-space actions."""
        actions = np.array(actions, np.float32)
        proprio = np.asarray(proprio, np.float32)
        self._check(proprio, actions.shape[-1])
        d = self.delta_action_dims
        actions[..., :d] -= proprio[..., None, :d]
        return actions

    def to_env(self, actions: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        """Inverse of `to_model`: model-space actions f32[..., H, A] -> env actions."""
        actions = np.array(actions, np.float32)
        proprio = np.asarray(proprio, np.float32)
        self._check(proprio, actions.shape[-1])
        d = self.delta_action_dims
        actions[..., :d] += proprio[..., None, :d]
        return actions


def chunk_rows(action: np.ndarray, state: np.ndarray, horizon: int, io: PolicyIO) -> np.ndarray:
    """Model-space actions of every (step t, offset h < horizon) pair of one episode, f32[N, A]:
    with delta actions the chunk's later entries lie farther from state[t], so the statistics must
    cover every offset the model predicts."""
    T = len(action)
    rows = []
    for h in range(min(horizon, T)):
        a = action[h:]  # a[t] = action[t + h]
        rows.append(io.to_model(a[:, None], state[: T - h])[:, 0])
    return np.concatenate(rows)


def policy_norm_stats(reader, io: PolicyIO, horizon: int) -> NormStats:
    """`NormStats` of the model-space state and actions of a dataset (an `EpisodeReader`); the
    dataset's own statistics when `io` is the identity."""
    if io.identity:
        stats = reader.norm_stats()
        if stats is None:
            raise ValueError(f"{reader.path} has no norm stats (python -m sketcher_jax.data.normalize)")
        return stats
    path = os.path.abspath(reader.path)
    return _policy_norm_stats(path, os.stat(path).st_mtime_ns, io, int(horizon))


@functools.lru_cache(maxsize=8)
def _policy_norm_stats(path: str, _mtime_ns: int, io: PolicyIO, horizon: int) -> NormStats:
    from sketcher_jax.data.episodes import EpisodeReader

    reader = EpisodeReader(path)
    acc = StatsAccumulator()
    for i in range(len(reader)):
        ep = reader[i]
        acc.add(io.state(ep.state), chunk_rows(ep.action, ep.state, horizon, io))
    return acc.result()
