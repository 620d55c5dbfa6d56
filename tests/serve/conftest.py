"""Shared fixtures of the serving tests: a tiny export (random weights) and its policy (one for the
session, so that every in-process server reuses its compiled calls)."""

import json

import jax
import pytest

from sketcher_jax import checkpoints
from sketcher_jax.agent import Policy
from sketcher_jax.models import SketcherModel, get_model_config
from sketcher_jax.text import Tokenizer


def make_tiny_export(path):
    """A `train.export`-style directory of the `tiny` model with random weights (no norm stats)."""
    model = SketcherModel(get_model_config("tiny"))
    checkpoints.save_export(path, model.init(jax.random.key(0)), model.config)
    assets = path / "assets"
    assets.mkdir(exist_ok=True)
    (assets / "tokenizer.model").write_bytes(Tokenizer().serialized_model)
    (assets / "config.json").write_text(json.dumps({"data": {"max_len": 448}}))
    return path


@pytest.fixture(scope="session")
def tiny_export(tmp_path_factory):
    return make_tiny_export(tmp_path_factory.mktemp("serve") / "export")


@pytest.fixture(scope="session")
def policy(tiny_export):
    return Policy.load(tiny_export, max_reasoning_tokens=24)
