"""Shared tokenizer / sequence builder / sample config for the data tests."""

import pytest

from sketcher_jax.data import SampleConfig
from sketcher_jax.text import SequenceBuilder, Tokenizer

H = 4
TEXT_LEN = 320


@pytest.fixture(scope="session")
def tokenizer():
    return Tokenizer()


@pytest.fixture(scope="session")
def sequences(tokenizer):
    return SequenceBuilder(
        tokenizer, max_len=3 * 4 + TEXT_LEN + 1 + H, tokens_per_image=4, action_tokens=1 + H
    )


@pytest.fixture(scope="session")
def sample_config():
    return SampleConfig(action_horizon=H, image_size=16, action_dim=8)
