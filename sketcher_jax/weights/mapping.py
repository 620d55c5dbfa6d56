"""THE mapping table between openpi's pi0 parameter tree and ours, and the engine that applies it.

Paths are '/'-joined keys. openpi paths are relative to the `params` item of an openpi checkpoint
(what `openpi.models.model.restore_params` returns); big_vision PaliGemma `.npz` keys are the same
paths with `params/` in place of `PaliGemma/` (see `sketcher_jax.weights.paligemma`). Our paths are
those of `SketcherModel(config).init(rng)` with `config.scan=True` (unscanned configs are stacked /
unstacked around the table, see `stack_layers`).

Every transform is a reversible reshape: openpi's einsum layouts (`q_einsum/w` [L, N, D, H],
`kv_einsum/w` [L, 2, K, D, H], `attn_vec_einsum/w` [L, N, H, D], `gating_einsum` [L, 2, D, F] with
index 0 the gate, `linear` [L, F, D]; flax `Dense`/`DenseGeneral`/`Conv` kernels) are ours, so no
transposes are needed. The only reshape is SigLIP's learned position embedding, which openpi and
big_vision store with a leading batch axis of 1. `L` is the scanned layer axis (27 for SigLIP
So400m, 18 for both Gemma streams at pi0 size).

    openpi path (under `params`)                   ours                                          transform
    --- vision: SigLIP, `img`; V = PaliGemma/img/Transformer/encoderblock ------------------------------
    PaliGemma/img/embedding/{kernel,bias}          img/patch_embed/{kernel,bias}
    PaliGemma/img/pos_embedding [1, P, W]          img/pos_embedding [P, W]                      axis 0 off
    V/LayerNorm_0/{scale,bias}                     img/encoder/blocks/ln_attn/{scale,bias}
    V/LayerNorm_1/{scale,bias}                     img/encoder/blocks/ln_mlp/{scale,bias}
    V/MultiHeadDotProductAttention_0/{query,key,value,out}/{kernel,bias}
                                                   img/encoder/blocks/attn/{query,key,value,out}_{kernel,bias}
    V/MlpBlock_0/Dense_0/{kernel,bias}             img/encoder/blocks/mlp/fc1/{kernel,bias}
    V/MlpBlock_0/Dense_1/{kernel,bias}             img/encoder/blocks/mlp/fc2/{kernel,bias}
    PaliGemma/img/Transformer/encoder_norm/{scale,bias}  img/encoder/encoder_norm/{scale,bias}
    PaliGemma/img/head/{kernel,bias}               img/head/{kernel,bias}
    --- backbone (s = "") and action expert (s = "_1"): Gemma, `llm`; G = PaliGemma/llm/layers ---------
    PaliGemma/llm/embedder/input_embedding         llm/input_embedding
    G/attn/{q,kv,attn_vec}_einsum{s}/w             llm/layers/attn/{q,kv,attn_vec}_einsum{s}
    G/mlp{s}/{gating_einsum,linear}                llm/layers/mlp{s}/{gating_einsum,linear}
    G/{pre_attention_norm,pre_ffw_norm}{s}/scale   llm/layers/{pre_attention_norm,pre_ffw_norm}{s}/scale
    PaliGemma/llm/final_norm{s}/scale              llm/final_norm{s}/scale
    --- pi0 action head (nnx.Linear) -------------------------------------------------------------------
    {state_proj,action_in_proj,action_time_mlp_in,action_time_mlp_out,action_out_proj}/{kernel,bias}: same

Source leaves this model has no equivalent for (`DROPPABLE`) are dropped and reported by name, but only
when the caller allows a partial import, because the imported model then computes a different function:
pi0.5's `time_mlp_in/out` and the adaRMS modulation `Dense_0` of the expert's norms (pi0.5 also lacks
`state_proj`, `action_time_mlp_*` and the expert norms' `scale`, which are then freshly initialised),
and LoRA adapters (`lora_a`/`lora_b`; merge them into the base weights first). NNX-saved trees whose
every leaf ends in `/value` are accepted (the suffix is stripped). Anything else that does not match is an
error listing every offending path: unexpected source leaves, missing leaves, shape mismatches.

Openpi's `qkv_einsum` (used when num_kv_heads == num_heads) has no entry: every variant here has fewer
kv heads than query heads, and such a config is rejected with a clear error.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import flax.linen as nn
import jax
import numpy as np

from sketcher_jax.checkpoints import flatten, unflatten
from sketcher_jax.models.config import ModelConfig
from sketcher_jax.models.model import SketcherModel

Flat = dict[str, Any]


class WeightsError(ValueError):
    """A source tree that does not fit the target (message lists every offending path)."""


# -- transforms ------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Reshape:
    """Reversible reshape: `openpi_shape(our_shape)` gives the source layout of a leaf of our shape."""

    name: str
    openpi_shape: Callable[[tuple[int, ...]], tuple[int, ...]]

    def to_ours(self, x, our_shape: tuple[int, ...]):
        return x.reshape(our_shape)

    def to_openpi(self, x):
        return x.reshape(self.openpi_shape(tuple(x.shape)))


LEADING_1 = Reshape("add/remove a leading axis of size 1", lambda s: (1, *s))


# -- the table -------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Entry:
    openpi: str
    ours: str
    transform: Reshape | None = None


_VIT = "PaliGemma/img/Transformer/encoderblock"
_MHA = f"{_VIT}/MultiHeadDotProductAttention_0"


def _gemma_stream(s: str) -> list[Entry]:
    L = "PaliGemma/llm/layers"
    return [
        Entry(f"{L}/attn/q_einsum{s}/w", f"llm/layers/attn/q_einsum{s}"),
        Entry(f"{L}/attn/kv_einsum{s}/w", f"llm/layers/attn/kv_einsum{s}"),
        Entry(f"{L}/attn/attn_vec_einsum{s}/w", f"llm/layers/attn/attn_vec_einsum{s}"),
        Entry(f"{L}/mlp{s}/gating_einsum", f"llm/layers/mlp{s}/gating_einsum"),
        Entry(f"{L}/mlp{s}/linear", f"llm/layers/mlp{s}/linear"),
        Entry(f"{L}/pre_attention_norm{s}/scale", f"llm/layers/pre_attention_norm{s}/scale"),
        Entry(f"{L}/pre_ffw_norm{s}/scale", f"llm/layers/pre_ffw_norm{s}/scale"),
        Entry(f"PaliGemma/llm/final_norm{s}/scale", f"llm/final_norm{s}/scale"),
    ]


TABLE: tuple[Entry, ...] = (
    # vision (SigLIP)
    Entry("PaliGemma/img/embedding/kernel", "img/patch_embed/kernel"),
    Entry("PaliGemma/img/embedding/bias", "img/patch_embed/bias"),
    Entry("PaliGemma/img/pos_embedding", "img/pos_embedding", LEADING_1),
    Entry(f"{_VIT}/LayerNorm_0/scale", "img/encoder/blocks/ln_attn/scale"),
    Entry(f"{_VIT}/LayerNorm_0/bias", "img/encoder/blocks/ln_attn/bias"),
    Entry(f"{_VIT}/LayerNorm_1/scale", "img/encoder/blocks/ln_mlp/scale"),
    Entry(f"{_VIT}/LayerNorm_1/bias", "img/encoder/blocks/ln_mlp/bias"),
    *(
        Entry(f"{_MHA}/{n}/{p}", f"img/encoder/blocks/attn/{n}_{p}")
        for n in ("query", "key", "value", "out")
        for p in ("kernel", "bias")
    ),
    Entry(f"{_VIT}/MlpBlock_0/Dense_0/kernel", "img/encoder/blocks/mlp/fc1/kernel"),
    Entry(f"{_VIT}/MlpBlock_0/Dense_0/bias", "img/encoder/blocks/mlp/fc1/bias"),
    Entry(f"{_VIT}/MlpBlock_0/Dense_1/kernel", "img/encoder/blocks/mlp/fc2/kernel"),
    Entry(f"{_VIT}/MlpBlock_0/Dense_1/bias", "img/encoder/blocks/mlp/fc2/bias"),
    Entry("PaliGemma/img/Transformer/encoder_norm/scale", "img/encoder/encoder_norm/scale"),
    Entry("PaliGemma/img/Transformer/encoder_norm/bias", "img/encoder/encoder_norm/bias"),
    Entry("PaliGemma/img/head/kernel", "img/head/kernel"),
    Entry("PaliGemma/img/head/bias", "img/head/bias"),
    # backbone (Gemma 2B) and action expert (Gemma 300M)
    Entry("PaliGemma/llm/embedder/input_embedding", "llm/input_embedding"),
    *_gemma_stream(""),
    *_gemma_stream("_1"),
    # pi0 action head
    *(
        Entry(f"{m}/{p}", f"{m}/{p}")
        for m in (
            "state_proj",
            "action_in_proj",
            "action_time_mlp_in",
            "action_time_mlp_out",
            "action_out_proj",
        )
        for p in ("kernel", "bias")
    ),
)

# Source leaves with no equivalent here: (regex over the openpi path, reason). Dropped only on request.
DROPPABLE: tuple[tuple[str, str], ...] = (
    (r"time_mlp_(in|out)/(kernel|bias)", "pi0.5 time MLP feeding adaRMS (no adaptive norms here)"),
    (
        r"PaliGemma/llm/(layers/)?(pre_attention_norm|pre_ffw_norm|final_norm)_1/Dense_0/(kernel|bias)",
        "pi0.5 adaRMS modulation of an expert norm (no adaptive norms here)",
    ),
    (r".*lora_[ab]", "LoRA adapter (not merged: merge it into its base weight before importing)"),
)

COMPONENTS = ("vision", "backbone", "expert", "action head")


def component(our_path: str) -> str:
    """Which part of the model a leaf of ours belongs to."""
    if our_path.startswith("img/"):
        return "vision"
    if our_path.startswith("llm/"):
        parts = our_path.split("/")
        return (
            "expert" if any(p.endswith("_1") and not p.startswith("layers_") for p in parts) else "backbone"
        )
    return "action head"


def _check_table() -> None:
    for attr in ("openpi", "ours"):
        paths = [getattr(e, attr) for e in TABLE]
        if len(set(paths)) != len(paths):
            raise AssertionError(f"duplicate {attr} paths in the weights table")


_check_table()
BY_OURS: dict[str, Entry] = {e.ours: e for e in TABLE}
BY_OPENPI: dict[str, Entry] = {e.openpi: e for e in TABLE}


# -- flat trees ------------------------------------------------------------------------------------------


def strip_nnx_value(flat: Flat) -> Flat:
    """NNX `State` checkpoints end every leaf path with '/value'; strip it (only if all leaves have it)."""
    if flat and all(p.endswith("/value") for p in flat):
        return {p[: -len("/value")]: v for p, v in flat.items()}
    return flat


@functools.lru_cache(maxsize=16)
def _abstract(config: ModelConfig) -> tuple[tuple[str, jax.ShapeDtypeStruct], ...]:
    return tuple(flatten(nn.unbox(SketcherModel(config).abstract_params())).items())


def our_abstract(config: ModelConfig) -> Flat:
    """Our params as {path: ShapeDtypeStruct} (eval_shape; nothing allocated), in the config's layout."""
    return dict(_abstract(config))


_UNSCANNED = (
    ("img/encoder/blocks", re.compile(r"img/encoder/blocks_(\d+)/(.*)")),
    ("llm/layers", re.compile(r"llm/layers_(\d+)/(.*)")),
)


def stack_layers(flat: Flat, config: ModelConfig) -> Flat:
    """Our tree in `config`'s layout -> the scanned layout of the table (identity when config.scan).

    With scan=False the blocks are `img/encoder/blocks_{i}/...` and `llm/layers_{i}/...`; they are
    stacked on a new leading axis in layer order."""
    if config.scan:
        return dict(flat)
    out: Flat = {}
    groups: dict[str, dict[int, Any]] = {}
    for path, v in flat.items():
        for scanned, pattern in _UNSCANNED:
            if m := pattern.fullmatch(path):
                groups.setdefault(f"{scanned}/{m.group(2)}", {})[int(m.group(1))] = v
                break
        else:
            out[path] = v
    for path, layers in groups.items():
        if sorted(layers) != list(range(len(layers))):
            raise WeightsError(f"{path}: layers {sorted(layers)} are not 0..{len(layers) - 1}")
        out[path] = np.stack([np.asarray(layers[i]) for i in range(len(layers))])
    return out


def unstack_layers(flat: Flat, config: ModelConfig) -> Flat:
    """Inverse of `stack_layers`: the table's scanned layout -> `config`'s layout."""
    if config.scan:
        return dict(flat)
    out: Flat = {}
    for path, v in flat.items():
        for scanned, _ in _UNSCANNED:
            if path.startswith(scanned + "/"):
                for i in range(v.shape[0]):
                    out[f"{scanned}_{i}/{path[len(scanned) + 1 :]}"] = v[i]
                break
        else:
            out[path] = v
    return out


def _scanned_abstract(config: ModelConfig) -> Flat:
    return our_abstract(config.replace(scan=True))


def check_supported(config: ModelConfig) -> None:
    """Configs the openpi layout cannot express are an error (see the module docstring)."""
    if config.backbone.num_kv_heads == config.backbone.num_heads:
        raise WeightsError(
            "num_kv_heads == num_heads: openpi stores such attention as one `qkv_einsum`, which this "
            "mapping does not support (every sketcher variant uses fewer kv heads)"
        )


def openpi_layout(config: ModelConfig) -> Flat:
    """The openpi tree for `config` as {openpi path: ShapeDtypeStruct}, from the table's inverse."""
    check_supported(config)
    out = {}
    for path, sds in _scanned_abstract(config).items():
        e = BY_OURS[path]
        shape = e.transform.openpi_shape(tuple(sds.shape)) if e.transform else tuple(sds.shape)
        out[e.openpi] = jax.ShapeDtypeStruct(shape, sds.dtype)
    return out


def openpi_pi05_layout(config: ModelConfig) -> Flat:
    """The tree openpi's pi0.5 (`Pi0Config(pi05=True)`) builds at our sizes, as ShapeDtypeStructs: no
    `state_proj` / `action_time_mlp_*`; `time_mlp_in/out` [W_e, W_e]; each expert norm is adaptive
    (`Dense_0` from the time embedding [W_e] to scale/shift/gate [3 W_e], no `scale`)."""
    base = openpi_layout(config)
    dt = next(iter(base.values())).dtype
    W, L = config.expert.width, config.expert.depth
    drop = ("state_proj/", "action_time_mlp_in/", "action_time_mlp_out/")
    norms = ("layers/pre_attention_norm_1", "layers/pre_ffw_norm_1", "final_norm_1")
    out = {
        p: v
        for p, v in base.items()
        if not p.startswith(drop) and p not in {f"PaliGemma/llm/{n}/scale" for n in norms}
    }
    sds = lambda *shape: jax.ShapeDtypeStruct(shape, dt)  # noqa: E731
    for m in ("time_mlp_in", "time_mlp_out"):
        out[f"{m}/kernel"], out[f"{m}/bias"] = sds(W, W), sds(W)
    for n in norms:
        lead = (L,) if n.startswith("layers/") else ()
        out[f"PaliGemma/llm/{n}/Dense_0/kernel"] = sds(*lead, W, 3 * W)
        out[f"PaliGemma/llm/{n}/Dense_0/bias"] = sds(*lead, 3 * W)
    return out


# -- import / export -------------------------------------------------------------------------------------


@dataclasses.dataclass
class ImportReport:
    """What an import did with every leaf: mapped (ours <- source), dropped (source, why), initialised
    (ours, why), casts (ours, 'src->dst' dtype)."""

    source: str
    mapped: dict[str, str] = dataclasses.field(default_factory=dict)
    dropped: dict[str, str] = dataclasses.field(default_factory=dict)
    initialised: dict[str, str] = dataclasses.field(default_factory=dict)
    casts: dict[str, str] = dataclasses.field(default_factory=dict)

    def counts(self) -> dict[str, dict[str, int]]:
        """Leaves per component: {'vision': {'mapped': n, 'initialised': m}, ...}."""
        out = {c: {"mapped": 0, "initialised": 0} for c in COMPONENTS}
        for p in self.mapped:
            out[component(p)]["mapped"] += 1
        for p in self.initialised:
            out[component(p)]["initialised"] += 1
        return out

    def summary(self) -> str:
        lines = [f"import from {self.source}:"]
        for c, n in self.counts().items():
            lines.append(f"  {c:<12} mapped {n['mapped']:>3}  initialised {n['initialised']:>3}")
        lines.append(
            f"  total        mapped {len(self.mapped):>3}  initialised {len(self.initialised):>3}"
            f"  dropped {len(self.dropped)}"
        )
        for p, why in sorted(self.dropped.items()):
            lines.append(f"  dropped     {p}: {why}")
        for p, why in sorted(self.initialised.items()):
            lines.append(f"  initialised {p}: {why}")
        if self.casts:
            kinds: dict[str, int] = {}
            for c in self.casts.values():
                kinds[c] = kinds.get(c, 0) + 1
            lines.append("  dtype casts: " + ", ".join(f"{k} x{n}" for k, n in sorted(kinds.items())))
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "counts": self.counts()}


def _droppable(path: str) -> str | None:
    for pattern, why in DROPPABLE:
        if re.fullmatch(pattern, path):
            return why
    return None


def _fmt(title: str, items: list[str]) -> str:
    return f"  {title} ({len(items)}):\n" + "\n".join(f"    {i}" for i in items)


def init_leaves(config: ModelConfig, paths: Iterable[str], seed: int) -> Flat:
    """Fresh initial values (our init, `seed`) of only `paths` (scanned layout); jit drops the rest."""
    paths = sorted(paths)
    if not paths:
        return {}
    model = SketcherModel(config.replace(scan=True))

    @jax.jit
    def run(rng):
        flat = flatten(model.init(rng))
        return {p: flat[p] for p in paths}

    return {p: np.asarray(v) for p, v in run(jax.random.key(seed)).items()}


def from_openpi(
    source: Mapping[str, Any],
    config: ModelConfig,
    *,
    source_name: str = "openpi",
    allow_partial: bool = False,
    expect_missing: Callable[[str], str | None] | None = None,
    seed: int = 0,
    dry_run: bool = False,
) -> tuple[dict | None, ImportReport]:
    """Flat openpi-layout source {path: array} -> (our params pytree in `config`'s layout, report).

    Leaves are cast to `config.param_dtype`. Target leaves without a source are an error unless
    `expect_missing(path)` returns a reason (PaliGemma: the expert and the action head) or
    `allow_partial`; they are then initialised with `seed`. Source leaves matching `DROPPABLE` are an
    error unless `allow_partial`. Unmatched source leaves and shape mismatches are always an error.
    `dry_run` checks shapes only (leaves may be ShapeDtypeStructs) and returns (None, report).
    """
    check_supported(config)
    source = strip_nnx_value(dict(source))
    target = _scanned_abstract(config)
    report = ImportReport(source_name)
    out: Flat = {}
    mismatched, unexpected, dropped_refused, missing = [], [], [], []

    for src_path, value in sorted(source.items()):
        e = BY_OPENPI.get(src_path)
        if e is None:
            if (why := _droppable(src_path)) is None:
                unexpected.append(src_path)
            elif allow_partial:
                report.dropped[src_path] = why
            else:
                dropped_refused.append(f"{src_path}: {why}")
            continue
        want = target[e.ours]
        want_src = e.transform.openpi_shape(tuple(want.shape)) if e.transform else tuple(want.shape)
        if tuple(value.shape) != want_src:
            mismatched.append(f"{src_path}: got {tuple(value.shape)}, expected {want_src} (-> {e.ours})")
            continue
        if np.dtype(value.dtype) != np.dtype(want.dtype):
            report.casts[e.ours] = f"{np.dtype(value.dtype)}->{np.dtype(want.dtype)}"
        report.mapped[e.ours] = src_path
        if dry_run:
            out[e.ours] = want
            continue
        arr = np.asarray(value)
        if e.transform:
            arr = e.transform.to_ours(arr, tuple(want.shape))
        out[e.ours] = arr.astype(want.dtype) if arr.dtype != want.dtype else arr

    to_init = {}
    for path in sorted(set(target) - set(out)):
        if any(m.endswith(f"(-> {path})") for m in mismatched):
            continue
        why = expect_missing(path) if expect_missing else None
        if why is None and allow_partial:
            why = f"not in the {source_name} source (partial import)"
        if why is None:
            missing.append(f"{path} (from {BY_OURS[path].openpi})")
        else:
            to_init[path] = why

    if mismatched or unexpected or dropped_refused or missing:
        parts = [f"cannot import {source_name} weights into this config:"]
        if mismatched:
            parts.append(_fmt("shape mismatches", mismatched))
            if len(mismatched) > len(target) // 2:
                parts.append("  (most shapes differ: is the model variant / --variant right?)")
        if missing:
            parts.append(_fmt("missing leaves", missing))
        if unexpected:
            parts.append(_fmt("unexpected leaves (no mapping)", unexpected))
        if dropped_refused:
            parts.append(
                _fmt(
                    "leaves this model cannot use (pass allow_partial / --allow-partial to drop them)",
                    dropped_refused,
                )
            )
        raise WeightsError("\n".join(parts))

    report.initialised.update(to_init)
    if dry_run:
        return None, report
    for path, v in init_leaves(config, to_init, seed).items():
        out[path] = v.astype(target[path].dtype)
    return unflatten(unstack_layers(out, config)), report


def to_openpi(params: Mapping, config: ModelConfig) -> dict:
    """Our params pytree (in `config`'s layout) -> openpi's nested tree (numpy leaves); exact inverse of
    `from_openpi` for a full tree."""
    check_supported(config)
    flat = stack_layers({p: np.asarray(v) for p, v in flatten(params).items()}, config)
    target = _scanned_abstract(config)
    problems = []
    if missing := sorted(set(target) - set(flat)):
        problems.append(_fmt("missing leaves", missing))
    if extra := sorted(set(flat) - set(target)):
        problems.append(_fmt("unexpected leaves", extra))
    bad = [
        f"{p}: got {tuple(flat[p].shape)}, expected {tuple(target[p].shape)}"
        for p in sorted(set(flat) & set(target))
        if tuple(flat[p].shape) != tuple(target[p].shape)
    ]
    if bad:
        problems.append(_fmt("shape mismatches", bad))
    if problems:
        raise WeightsError("\n".join(["params do not match the model config:", *problems]))
    out = {}
    for path, v in flat.items():
        e = BY_OURS[path]
        out[e.openpi] = e.transform.to_openpi(v) if e.transform else v
    return unflatten(out)
