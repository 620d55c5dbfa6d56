"""PolicyIO: the state the policy sees, delta actions, and model-space norm stats (issue 14, defect 2)."""

import dataclasses

import numpy as np
import pytest

from sketcher_jax.data import PolicyIO, SampleBuilder, normalize, policy_norm_stats, write_dataset
from sketcher_jax.data.episodes import EpisodeReader
from sketcher_jax.data.transforms import chunk_rows
from tests.data import _synthetic

IO = PolicyIO(state_dims=3, delta_action_dims=2)


def test_round_trip_and_deltas():
    rng = np.random.default_rng(0)
    state = rng.normal(size=(2, 5)).astype(np.float32)
    actions = rng.normal(size=(2, 4, 4)).astype(np.float32)
    model = IO.to_model(actions, state)
    np.testing.assert_allclose(model[..., :2], actions[..., :2] - state[:, None, :2], rtol=1e-6)
    np.testing.assert_array_equal(model[..., 2:], actions[..., 2:])  # absolute dims untouched
    np.testing.assert_allclose(IO.to_env(model, state), actions, rtol=1e-6, atol=1e-6)
    assert IO.state(state).shape == (2, 3)
    assert PolicyIO().identity and not IO.identity


def test_bad_dims_are_named():
    with pytest.raises(ValueError, match="delta_action_dims=6"):
        PolicyIO(delta_action_dims=6).to_model(np.zeros((4, 4)), np.zeros(5))
    with pytest.raises(ValueError, match="state_dims=9"):
        PolicyIO(state_dims=9).state(np.zeros(5))
    with pytest.raises(ValueError, match="state_dims"):
        PolicyIO(state_dims=-2)


def test_from_config_defaults_to_old_runs():
    assert PolicyIO.from_config({}) == PolicyIO()  # exports from before the keys existed
    assert PolicyIO.from_config({"state_dims": 6, "delta_action_dims": 4}) == PolicyIO(6, 4)


def test_chunk_rows_cover_every_offset():
    T, H = 6, 3
    state = np.arange(T, dtype=np.float32)[:, None].repeat(5, 1)
    action = (np.arange(T, dtype=np.float32)[:, None] + 10).repeat(4, 1)
    rows = chunk_rows(action, state, H, IO)
    assert rows.shape == (T + (T - 1) + (T - 2), 4)
    # offset h: action[t + h] - state[t] = 10 + h on the delta dims
    assert sorted(set(rows[:, 0].tolist())) == [10.0, 11.0, 12.0]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("io") / "ds"
    write_dataset(path, [_synthetic.episode(0), _synthetic.episode(1)])
    return EpisodeReader(path)


def test_samples_hide_the_dropped_state_dims(dataset, sequences, sample_config):
    """The policy must not see velocities / commands: the padded model state is zero past state_dims,
    and the chunk is the displacement from the current pose (normalised with model-space stats)."""
    cfg = dataclasses.replace(sample_config, io=IO)
    stats = policy_norm_stats(dataset, IO, cfg.action_horizon)
    assert stats.state.dim == 3 and stats.action.dim == _synthetic.ACTION_DIM
    builder = SampleBuilder(sequences, cfg, stats)
    ep = dataset[0]
    t = 7
    s = builder.action(ep, t)
    assert np.all(s["state"][3:] == 0)
    np.testing.assert_allclose(s["state"][:3], normalize(ep.state[t, :3], stats.state), rtol=1e-5)
    want = normalize(
        IO.to_model(ep.action[t : t + cfg.action_horizon][None], ep.state[t][None])[0], stats.action
    )
    np.testing.assert_allclose(s["actions"][:, : _synthetic.ACTION_DIM], want, rtol=1e-5, atol=1e-6)
