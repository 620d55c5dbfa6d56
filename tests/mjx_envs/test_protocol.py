"""The evaluation protocol holds out the training layouts: evaluation env keys (`evaluate.eval_keys`)
never equal a training episode's key (`generate._episode_keys`), and no evaluation episode starts from a
training episode's layout, for the seeds the experiment uses."""

import zlib

import jax
import numpy as np
import pytest

import mjx_envs
from mjx_envs.evaluate import EVAL_STREAM, eval_keys
from mjx_envs.generate import _episode_keys

N = 64  # episodes per side: layouts are compared pairwise


def test_key_streams_are_disjoint():
    assert EVAL_STREAM not in {zlib.crc32(t.encode()) & 0x7FFFFFFF for t in mjx_envs.TASKS}
    train = {
        tuple(k)
        for seed in range(3)
        for t in mjx_envs.TASKS
        for k in np.asarray(_episode_keys(seed, t, 0, N))
    }
    evals = {tuple(k) for seed in range(3) for k in np.asarray(eval_keys(seed, N))}
    assert len(train) == 3 * len(mjx_envs.TASKS) * N and len(evals) == 3 * N  # no key repeats inside either
    assert not train & evals


def _layouts(env, keys) -> np.ndarray:
    """f32[n, 3 * objects]: every object's position at reset, per key (batches of 32: CPU-safe)."""
    reset = jax.jit(jax.vmap(lambda k: env.obj_pos(env.reset(k).data)))
    return np.concatenate(
        [np.asarray(reset(keys[i : i + 32])).reshape(32, -1) for i in range(0, len(keys), 32)]
    )


@pytest.mark.parametrize("task", ["place_a2b_left", "stack_blocks"])
def test_no_evaluation_layout_is_a_training_layout(task):
    env = mjx_envs.make(task)
    train = _layouts(env, _episode_keys(0, task, 0, N))
    for seed in (0, 1):
        evals = _layouts(env, eval_keys(seed, N))
        dist = np.linalg.norm(train[:, None] - evals[None], axis=-1)  # [train, eval] metres
        assert dist.min() > 1e-3, f"eval seed {seed} replays a training layout"
    # The check would catch a replay: the training keys themselves give distance 0.
    again = _layouts(env, _episode_keys(0, task, 0, 32))
    assert np.linalg.norm(train[:, None] - again[None], axis=-1).min() == 0.0
