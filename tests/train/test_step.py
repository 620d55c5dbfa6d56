"""The jitted train step: augmentation + rendering inside the step, loss goes down, EMA, determinism;
frozen groups are not differentiated and do not enter the clipping norm; EMA once per applied update."""

import functools

import jax
import jax.extend.core
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from configs import stage3
from sketcher_jax.data import SampleBuilder, SampleConfig
from sketcher_jax.model_inputs import model_batch
from sketcher_jax.models import SketcherModel, get_model_config
from sketcher_jax.text import SequenceBuilder, Tokenizer
from tests.data import _synthetic as synthetic
from train.optimizer import make_optimizer, micro_steps
from train.step import StepConfig, TrainState, augmented_batch, init_state, make_train_step

B, L = 4, 200


@pytest.fixture(scope="module")
def model():
    return SketcherModel(get_model_config("tiny"))


def raw_batch(model):
    """2 reasoning + 2 action samples of a synthetic episode, built by the data package."""
    c = model.config
    seq = SequenceBuilder(
        Tokenizer(),
        max_len=c.image_tokens + L + 1 + c.action_horizon,
        tokens_per_image=c.vision.num_patches,
        action_tokens=1 + c.action_horizon,
    )
    cfg = SampleConfig(
        action_horizon=c.action_horizon, image_size=c.vision.image_size, action_dim=c.action_dim
    )
    reasoning, action = SampleBuilder(seq, cfg).episode_samples(synthetic.episode(0))
    picked = [reasoning[0], action[3], reasoning[1], action[20]]
    return {k: np.stack([x[k] for x in picked]) for k in picked[0]}


def test_augmented_batch_renders_the_sketch_into_the_reference_slot(model):
    raw = raw_batch(model)
    assert raw["images"].shape == (B, 3, 64, 64, 3) and raw["sketch_valid"].any()
    plain = model_batch(raw)
    same = augmented_batch(raw, jax.random.key(0), StepConfig(perturb=False))
    np.testing.assert_array_equal(np.asarray(same.obs.images), np.asarray(plain.obs.images))
    drawn = np.asarray(plain.obs.images[:, 2])
    reference = raw["images"][:, 2].astype(np.float32) / 127.5 - 1.0
    valid = raw["sketch_valid"]
    assert (np.abs(drawn - reference).max(axis=(1, 2, 3)) > 0.1)[valid].all()  # sketch drawn
    moved = augmented_batch(raw, jax.random.key(0), StepConfig(perturb=True, point_radius=8.0))
    assert np.abs(np.asarray(moved.obs.images[:, 2]) - drawn)[valid].max() > 0.1  # and perturbed
    np.testing.assert_array_equal(np.asarray(moved.obs.images[:, :2]), np.asarray(plain.obs.images[:, :2]))


def test_train_step_learns_and_is_deterministic(model):
    cfg = stage3.get_config("tiny")
    cfg.optimizer.frozen = ("vision",)
    cfg.optimizer.lr.llm = cfg.optimizer.lr.expert = 1e-3
    cfg.optimizer.warmup_fraction = 0.0
    tx, _ = make_optimizer(cfg, total_steps=40)
    step = jax.jit(
        make_train_step(model, tx, StepConfig(ema_decay=0.9, frozen=("vision",))), donate_argnums=0
    )
    raw = jax.tree.map(jnp.asarray, raw_batch(model))
    losses = []
    state = init_state(model, tx, jax.random.key(0), ema=True)
    for _ in range(40):
        state, m = step(state, raw, jax.random.key(1))
        losses.append(float(m["loss"]))
    assert int(state.step) == 40
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])
    assert np.isfinite(float(m["grad_norm"]))
    # EMA lags the params but is close
    diff = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), state.params, state.ema_params)
    assert 0 < max(jax.tree.leaves(diff)) < 1.0
    # same inputs, same keys -> bitwise same losses
    state2 = init_state(model, tx, jax.random.key(0), ema=True)
    again = []
    for _ in range(3):
        state2, m = step(state2, raw, jax.random.key(1))
        again.append(float(m["loss"]))
    assert again == losses[:3]


def test_action_batch_without_text_padding_has_the_same_loss_and_gradient(model):
    """data.action_text_len cuts action batches to their valid text (`TrimText`): the padding is masked
    out of attention and loss, so the step's loss, metrics and gradient are those of the full batch."""
    from sketcher_jax.data import TrimText

    raw = raw_batch(model)
    action = {k: v[raw["is_action"]] for k, v in raw.items()}
    cut = TrimText(48).map(action)
    assert cut["tokens"].shape[1] == 48 < action["tokens"].shape[1]
    params = model.init(jax.random.key(0))

    @jax.jit
    def loss_and_grad(params, raw):
        fn = lambda p: model.loss(p, augmented_batch(raw, jax.random.key(2), StepConfig()), jax.random.key(3))  # noqa: E731
        return jax.value_and_grad(fn, has_aux=True)(params)

    (full_loss, full_m), full_g = loss_and_grad(params, action)
    (cut_loss, cut_m), cut_g = loss_and_grad(params, cut)
    np.testing.assert_allclose(float(cut_loss), float(full_loss), rtol=1e-5)
    for k in ("text_loss", "action_loss", "token_accuracy", "gate_accuracy", "text_tokens"):
        np.testing.assert_allclose(float(cut_m[k]), float(full_m[k]), rtol=1e-5, atol=1e-7)
    for a, b in zip(jax.tree.leaves(cut_g), jax.tree.leaves(full_g)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


def test_a_reasoning_and_an_action_part_make_one_update_of_both_losses(model):
    """data.action_text_len: a micro-batch comes as a reasoning part and a trimmed action part, one
    micro-step each (`micro_steps` = 2 for MultiSteps), each loss scaled by `mode_parts`, so the applied
    update follows grad(L_R) + grad(L_A), the gradient of a mixed batch's two terms (SGD at LR 1 here)."""
    from sketcher_jax.data import TrimText

    cfg = stage3.get_config("tiny")
    cfg.data.action_text_len = 48
    assert micro_steps(cfg) == 2
    params = model.init(jax.random.key(0))
    assert isinstance(make_optimizer(cfg, total_steps=10)[0].init(params), optax.MultiStepsState)
    cfg.data.reasoning = False
    assert micro_steps(cfg) == 1  # the pi0-style baseline has no reasoning part
    cfg.data.reasoning, cfg.grad_accumulation = True, 2
    assert micro_steps(cfg) == 4
    tx = optax.MultiSteps(optax.sgd(1.0), every_k_schedule=2)
    step_cfg = StepConfig(perturb=False, mode_parts=2)
    step = jax.jit(make_train_step(model, tx, step_cfg))
    raw = raw_batch(model)
    parts = [{k: v[raw["is_action"] == a] for k, v in raw.items()} for a in (False, True)]
    parts[1] = TrimText(48).map(parts[1])
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params))
    grads = []
    for part in parts:
        _, k_loss = jax.random.split(jax.random.fold_in(jax.random.key(1), state.step))
        loss = lambda p, part=part, k=k_loss: model.loss(p, augmented_batch(part, k, step_cfg), k)[0]  # noqa: E731
        grads.append(jax.jit(jax.grad(loss))(params))
        state, _ = step(state, part, jax.random.key(1))
    want = jax.tree.map(lambda p, a, b: p - (a + b), params, *grads)
    moved = [
        (np.asarray(a - p), np.asarray(b - p))
        for a, b, p in zip(*map(jax.tree.leaves, (state.params, want, params)))
    ]
    scale = max(np.abs(expected).max() for _, expected in moved)  # float32 rounding: relative to it
    for got, expected in moved:
        np.testing.assert_allclose(got, expected, rtol=1e-3, atol=1e-4 * scale)
    assert max(float(jnp.abs(a).max()) for a in jax.tree.leaves(grads[0])) > 0
    assert max(float(jnp.abs(a).max()) for a in jax.tree.leaves(grads[1])) > 0


# -- frozen groups and gradient accumulation -------------------------------------------------------------

DECAY = 0.5


class Probed:
    """The tiny model with one extra parameter in the frozen vision group, `img/probe`, adding probe^2
    to the loss: a frozen-group gradient as large as we like that must not touch the trained update."""

    def __init__(self, model):
        self.model = model

    def init(self, rng, probe: float):
        params = self.model.init(rng)
        return {**params, "img": {**params["img"], "probe": jnp.float32(probe)}}

    def loss(self, params, batch, rng, weights):
        img = {k: v for k, v in params["img"].items() if k != "probe"}
        loss, metrics = self.model.loss({**params, "img": img}, batch, rng, weights)
        loss = loss + params["img"]["probe"] ** 2
        return loss, dict(metrics, loss=loss)


@pytest.fixture(scope="module")
def accumulating(model):
    """(probed model, tx, jitted step): vision frozen, clipping on, 2 micro-steps per update, EMA."""
    cfg = stage3.get_config("tiny")
    cfg.optimizer.frozen, cfg.optimizer.clip_norm, cfg.optimizer.warmup_fraction = ("vision",), 1.0, 0.0
    cfg.optimizer.lr.llm = cfg.optimizer.lr.expert = 1e-3
    cfg.grad_accumulation = 2
    tx, _ = make_optimizer(cfg, total_steps=10)
    probed = Probed(model)
    step = jax.jit(make_train_step(probed, tx, StepConfig(ema_decay=DECAY, frozen=("vision",))))
    return probed, tx, step


def _state(probed, tx, probe: float, ema_offset: float = 0.0) -> TrainState:
    params = probed.init(jax.random.key(0), probe)
    ema = jax.tree.map(lambda p: p + ema_offset, params)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), ema_params=ema)


def test_frozen_gradient_neither_computed_nor_clipped(accumulating, model):
    """A huge gradient on a frozen parameter leaves the trained groups' update and the logged norms
    bitwise unchanged (before the fix it entered the clipping norm and shrank the update)."""
    probed, tx, step = accumulating
    raw = jax.tree.map(jnp.asarray, raw_batch(model))
    runs = []
    for probe in (0.0, 1e4):
        state = _state(probed, tx, probe)
        for _ in range(2):  # one applied update
            state, m = step(state, raw, jax.random.key(1))
        runs.append((state, m))
    (a, ma), (b, mb) = runs
    assert float(mb["loss"]) > 1e7  # the probe really is in the loss
    moved = jax.tree.map(
        lambda new, old: float(jnp.abs(new - old).max()), a.params, probed.init(jax.random.key(0), 0.0)
    )
    assert moved["llm"]["input_embedding"] > 0 and moved["action_out_proj"]["kernel"] > 0
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
        if x.ndim:  # every array but the probe itself
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert set(ma) >= {"grad_norm", "grad_norm/llm", "grad_norm/expert"} and "grad_norm/vision" not in ma
    for key in ("grad_norm", "grad_norm/llm", "grad_norm/expert"):
        assert float(ma[key]) == float(mb[key]) and np.isfinite(float(ma[key]))
    total = np.hypot(float(ma["grad_norm/llm"]), float(ma["grad_norm/expert"]))
    assert float(ma["grad_norm"]) == pytest.approx(total, rel=1e-5)


def test_ema_advances_once_per_applied_update(accumulating, model):
    """k=2 accumulation: the EMA is unchanged after the 1st micro-step and, after the 2nd, equals one
    incremental update toward the new params (before the fix it decayed on both: decay^2)."""
    probed, tx, step = accumulating
    raw = jax.tree.map(jnp.asarray, raw_batch(model))
    state = _state(probed, tx, 0.0, ema_offset=1.0)  # an EMA away from the params, so each decay shows
    ema0 = state.ema_params
    state, _ = step(state, raw, jax.random.key(1))
    for e, e0 in zip(jax.tree.leaves(state.ema_params), jax.tree.leaves(ema0)):
        np.testing.assert_array_equal(np.asarray(e), np.asarray(e0))
    state, _ = step(state, raw, jax.random.key(1))
    want = jax.tree.map(lambda p, e: (1 - DECAY) * p + DECAY * e, state.params, ema0)
    for e, w in zip(jax.tree.leaves(state.ema_params), jax.tree.leaves(want)):
        np.testing.assert_allclose(np.asarray(e), np.asarray(w), rtol=1e-6, atol=1e-6)


def _count(jaxpr, names: set[str]) -> int:
    """Equations with a primitive in `names` in a jaxpr and every jaxpr nested in it (scan, remat, pjit)."""
    n = 0
    for eqn in jaxpr.eqns:
        n += eqn.primitive.name in names
        for v in eqn.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    n += _count(sub.jaxpr, names)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    n += _count(sub, names)
    return n


def test_frozen_tower_has_no_backward_pass(model):
    """The traced step with vision frozen holds fewer matmuls / convolutions than with vision trained:
    the vision tower's backward pass is not built (before the fix both traced the same gradient)."""
    raw = jax.tree.map(jnp.asarray, raw_batch(model))
    counts = {}
    for frozen in ((), ("vision",)):
        cfg = stage3.get_config("tiny")
        cfg.optimizer.frozen = frozen
        tx, _ = make_optimizer(cfg, total_steps=10)
        state = jax.eval_shape(functools.partial(init_state, model, tx, ema=False), jax.random.key(0))
        jaxpr = jax.make_jaxpr(make_train_step(model, tx, StepConfig(frozen=frozen)))(
            state, raw, jax.random.key(1)
        )
        counts[frozen] = _count(jaxpr.jaxpr, {"dot_general", "conv_general_dilated"})
    assert 0 < counts[("vision",)] < counts[()]
