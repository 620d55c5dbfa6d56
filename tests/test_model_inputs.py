"""`model_inputs.model_batch` is the one bridge from sample dicts to the model's `Batch`: the data
package never imports the models package, and training and the agent build their inputs (the model
batch, the padded state) with the same functions. (`model_batch`'s rendering is tested with the
sample builder in tests/data/test_samples.py.)"""

import ast
from pathlib import Path

import numpy as np
import pytest

import sketcher_jax
from sketcher_jax import model_inputs
from sketcher_jax.agent import policy
from sketcher_jax.data import samples
from sketcher_jax.models import SketcherModel, get_model_config
from sketcher_jax.text import Tokenizer
from train import step

DATA = Path(sketcher_jax.__file__).parent / "data"


def _imported_modules(path: Path) -> set[str]:
    """Every module `path` imports, at module level or inside functions."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def test_the_data_package_does_not_import_the_models_package():
    files = sorted(DATA.glob("*.py"))
    assert any(f.name == "samples.py" for f in files)
    bad = {
        f.name: sorted(
            m
            for m in _imported_modules(f)
            if m.startswith(("sketcher_jax.models", "sketcher_jax.model_inputs"))
        )
        for f in files
    }
    assert {k: v for k, v in bad.items() if v} == {}
    assert not hasattr(samples, "model_batch")


def test_training_and_the_agent_share_model_batch():
    assert step.model_batch is model_inputs.model_batch
    assert policy.model_batch is model_inputs.model_batch


def test_policy_pads_the_state_like_the_samples():
    mcfg = get_model_config("tiny")
    text = 16
    pol = policy.Policy(
        SketcherModel(mcfg),
        None,  # never called: the jitted functions compile lazily
        Tokenizer(),
        max_len=mcfg.image_tokens + text + 1 + mcfg.action_horizon,
    )
    assert not hasattr(pol, "_pad")
    state = np.arange(2 * 3, dtype=np.float32).reshape(2, 3)
    np.testing.assert_array_equal(
        pol.model_state(state), samples.pad_dims(pol.io.state(state), mcfg.action_dim)
    )
    too_many = np.zeros((1, mcfg.action_dim + 1), np.float32)
    with pytest.raises(ValueError, match=f"state has {mcfg.action_dim + 1} dims, more than action_dim"):
        pol.model_state(too_many)


def _sketch_batch(sketches, valid, state_dim=16, size=64):
    from sketcher_jax.sketch import to_arrays

    arrays = [to_arrays(s, width=size, height=size) for s in sketches]
    batch = {
        samples.SKETCH_PREFIX + f: np.stack([np.asarray(getattr(a, f)) for a in arrays])
        for f in samples.SKETCH_FIELDS
    }
    B = len(sketches)
    batch.update(
        images=np.zeros((B, 3, size, size, 3), np.uint8),
        image_mask=np.ones((B, 3), bool),
        sketch_valid=np.asarray(valid),
        tokens=np.zeros((B, 4), np.int32),
        input_mask=np.ones((B, 4), bool),
        ar_mask=np.zeros((B, 4), bool),
        state=np.arange(B * state_dim, dtype=np.float32).reshape(B, state_dim),
        loss_mask=np.zeros((B, 4), bool),
        actions=np.zeros((B, 4, state_dim), np.float32),
        action_mask=np.zeros((B, 4, state_dim), bool),
    )
    return batch


def test_sketch_in_state_carries_the_grasp_point_and_goal():
    """The state's last 6 dims: grasp point (keypoint, else box centre) and goal (star, else arrow end)
    as u, v in [-1, 1], then presence flags; zeros for an invalid sketch; the other dims untouched."""
    from sketcher_jax.sketch import Sketch

    full = Sketch(
        boxes=((8, 8, 24, 16),), points=((16, 12),), star_points=((48, 32),), arrows=((16, 12, 48, 32),)
    )
    box_arrow = Sketch(boxes=((8, 8, 24, 16),), arrows=((16, 12, 40, 60),))
    batch = _sketch_batch([full, box_arrow, full], valid=[True, True, False])
    plain = np.asarray(model_inputs.model_batch(batch, render_sketch=False).obs.state)
    np.testing.assert_array_equal(plain, batch["state"])
    state = np.asarray(model_inputs.model_batch(batch, render_sketch=False, sketch_in_state=True).obs.state)
    np.testing.assert_array_equal(state[:, :-6], batch["state"][:, :-6])
    to_unit = lambda *px: [p / 64 * 2 - 1 for p in px]  # noqa: E731
    np.testing.assert_allclose(state[0, -6:], [*to_unit(16, 12, 48, 32), 1, 1], atol=1e-6)
    np.testing.assert_allclose(state[1, -6:], [*to_unit(16, 12, 40, 60), 1, 1], atol=1e-6)
    np.testing.assert_array_equal(state[2, -6:], np.zeros(6))


def test_sketch_in_state_needs_free_state_dims():
    from sketcher_jax.data.transforms import PolicyIO
    from train.input import ConfigError, check_dims

    mcfg = get_model_config("tiny")
    info = {"features": {"state": {"shape": [13]}, "action": {"shape": [5]}}}
    check_dims(info, PolicyIO(state_dims=6, sketch_state=True), mcfg, "tiny")
    with pytest.raises(ConfigError, match="data.sketch_state needs the state's last 6 dims"):
        check_dims(info, PolicyIO(state_dims=None, sketch_state=True), mcfg, "tiny")
    pol = policy.Policy(
        SketcherModel(mcfg),
        None,
        Tokenizer(),
        max_len=mcfg.image_tokens + 17 + mcfg.action_horizon,
        io=PolicyIO(sketch_state=True),
    )
    with pytest.raises(ValueError, match="only 10 of action_dim=16 are free"):
        pol.model_state(np.zeros((1, 13), np.float32))
