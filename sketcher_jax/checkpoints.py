"""Params-only export format: what `--config.init_from=DIR` and the agent load.

An export is a directory

    DIR/params/          Orbax checkpoint (StandardCheckpointer) of the plain params pytree
    DIR/model_config.json  `ModelConfig.to_dict()`; fixes every parameter shape and dtype
    DIR/metadata.json    {"format": "sketcher-jax-export", "version": 1, "num_params", "num_leaves",
                          "extra": {...}}: provenance (e.g. the import report: which leaves were
                          mapped from which source path, which were freshly initialised)

`save_export` writes everything into a hidden temporary sibling directory and renames it into place,
so an interrupted save leaves no half-written export at DIR. `load_export` checks the directory, the
JSON files and the params tree against the config's abstract params (missing / unexpected leaves, shape
and dtype mismatches, listed by path) before reading any array. Single-process: the importer CLI and
tests write exports; training only reads them (restoring onto any `shardings`).
"""

from __future__ import annotations

import functools
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from sketcher_jax.atomic import atomic_directory
from sketcher_jax.models.config import ModelConfig

FORMAT = "sketcher-jax-export"
VERSION = 1
PARAMS_DIR = "params"
CONFIG_FILE = "model_config.json"
METADATA_FILE = "metadata.json"


class ExportError(ValueError):
    """A directory that is not a (valid) export, or params that do not fit the config."""


def flatten(tree: Mapping, prefix: str = "") -> dict[str, Any]:
    """Nested dicts -> {'a/b/c': leaf} (the path convention of exports and the weights mapping)."""
    out = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{prefix}{k}/"))
        else:
            out[f"{prefix}{k}"] = v
    return out


def unflatten(flat: Mapping[str, Any]) -> dict:
    """{'a/b/c': leaf} -> nested dicts; inverse of `flatten`."""
    out: dict = {}
    for path, v in flat.items():
        node = out
        *parents, last = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = v
    return out


@functools.lru_cache(maxsize=16)
def _expected(model_config: ModelConfig) -> tuple[tuple[str, jax.ShapeDtypeStruct], ...]:
    import flax.linen as nn

    from sketcher_jax.models.model import SketcherModel

    return tuple(flatten(nn.unbox(SketcherModel(model_config).abstract_params())).items())


def expected_params(model_config: ModelConfig) -> dict[str, jax.ShapeDtypeStruct]:
    """{path: ShapeDtypeStruct} of the params a config defines (eval_shape; nothing allocated)."""
    return dict(_expected(model_config))


def check_params(got: Mapping[str, Any], model_config: ModelConfig, *, what: str = "params") -> None:
    """Raises ExportError listing missing / unexpected paths and shape / dtype mismatches.
    `got` is flat {path: anything with .shape and .dtype}."""
    want = expected_params(model_config)
    problems = []
    if missing := sorted(set(want) - set(got)):
        problems.append(("missing leaves", missing))
    if unexpected := sorted(set(got) - set(want)):
        problems.append(("unexpected leaves", unexpected))
    shapes, dtypes = [], []
    for p in sorted(set(want) & set(got)):
        g, w = got[p], want[p]
        if tuple(g.shape) != tuple(w.shape):
            shapes.append(f"{p}: got {tuple(g.shape)}, expected {tuple(w.shape)}")
        elif np.dtype(g.dtype) != np.dtype(w.dtype):
            dtypes.append(f"{p}: got {np.dtype(g.dtype)}, expected {np.dtype(w.dtype)}")
    if shapes:
        problems.append(("shape mismatches", shapes))
    if dtypes:
        problems.append(("dtype mismatches", dtypes))
    if problems:
        lines = [f"{what} do not match the model config:"]
        for title, items in problems:
            lines.append(f"  {title} ({len(items)}):")
            lines.extend(f"    {i}" for i in items)
        raise ExportError("\n".join(lines))


def save_export(
    path: str | os.PathLike,
    params: Mapping,
    model_config: ModelConfig,
    *,
    extra: dict | None = None,
    overwrite: bool = False,
) -> Path:
    """Writes an export of `params` (validated against `model_config`) to `path`, atomically.
    `extra` (JSON-serialisable) is stored as metadata["extra"]. Returns the absolute path."""
    path = Path(path).absolute()
    flat = flatten(params)
    check_params(flat, model_config)
    metadata = {
        "format": FORMAT,
        "version": VERSION,
        "num_params": int(sum(math.prod(v.shape) for v in flat.values())),
        "num_leaves": len(flat),
        "extra": extra or {},
    }
    try:
        meta_text = json.dumps(metadata, indent=1, sort_keys=True)
    except TypeError as e:
        raise ExportError(f"export metadata (extra) is not JSON-serialisable: {e}") from None
    if path.exists() and not overwrite:
        raise ExportError(f"{path} already exists (pass overwrite=True / --overwrite to replace it)")
    with atomic_directory(path) as tmp:
        with ocp.StandardCheckpointer() as ckptr:
            ckptr.save(tmp / PARAMS_DIR, unflatten(flat))
            ckptr.wait_until_finished()
        (tmp / CONFIG_FILE).write_text(json.dumps(model_config.to_dict(), indent=1, sort_keys=True))
        (tmp / METADATA_FILE).write_text(meta_text)
    return path


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ExportError(f"corrupt {what} {path}: {e}") from None


def read_export_info(path: str | os.PathLike) -> tuple[ModelConfig, dict]:
    """(model_config, metadata) of an export, without reading params; clear errors if it is not one."""
    path = Path(path)
    if not path.exists():
        raise ExportError(f"no export at {path}: the directory does not exist")
    if not path.is_dir():
        raise ExportError(f"no export at {path}: not a directory")
    missing = [n for n in (PARAMS_DIR, CONFIG_FILE, METADATA_FILE) if not (path / n).exists()]
    if missing:
        raise ExportError(f"{path} is not a sketcher-jax export: missing {', '.join(missing)}")
    metadata = _read_json(path / METADATA_FILE, "export metadata")
    if not isinstance(metadata, dict) or metadata.get("format") != FORMAT:
        raise ExportError(f"corrupt export metadata {path / METADATA_FILE}: format is not {FORMAT!r}")
    if metadata.get("version") != VERSION:
        raise ExportError(f"export {path} has version {metadata.get('version')!r}; this code reads {VERSION}")
    try:
        model_config = ModelConfig.from_dict(_read_json(path / CONFIG_FILE, "model config"))
    except (TypeError, ValueError) as e:
        if isinstance(e, ExportError):
            raise
        raise ExportError(f"corrupt model config {path / CONFIG_FILE}: {e}") from None
    return model_config, metadata


def _tree_metadata(params_dir: Path) -> dict[str, Any]:
    """Flat {path: ArrayMetadata} of an Orbax checkpoint (shapes and dtypes, no arrays read)."""
    try:
        with ocp.StandardCheckpointer() as ckptr:
            md = ckptr.metadata(params_dir)
    except Exception as e:  # Orbax raises many types for unreadable directories
        raise ExportError(f"corrupt params checkpoint {params_dir}: {type(e).__name__}: {e}") from None
    md = getattr(md, "item_metadata", md)
    md = getattr(md, "tree", md)
    if not isinstance(md, Mapping):
        raise ExportError(f"corrupt params checkpoint {params_dir}: no tree metadata")
    return flatten(md)


def load_export(path: str | os.PathLike, *, shardings: Any = None) -> tuple[dict, ModelConfig, dict]:
    """Reads an export -> (params, model_config, metadata).

    `shardings`: None (first local device), one `jax.sharding.Sharding` for every leaf, or a pytree
    of shardings shaped like the params. The tree is validated against the config before any array
    is read."""
    path = Path(path).expanduser().absolute()  # Orbax reads relative paths as something else
    model_config, metadata = read_export_info(path)
    stored = _tree_metadata(path / PARAMS_DIR)
    check_params(stored, model_config, what=f"params in {path / PARAMS_DIR}")
    want = expected_params(model_config)
    if shardings is None:
        shardings = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    if isinstance(shardings, jax.sharding.Sharding):
        flat_sh = dict.fromkeys(want, shardings)
    else:
        flat_sh = flatten(shardings)
        if set(flat_sh) != set(want):
            raise ExportError(
                "shardings do not match the params: missing "
                f"{sorted(set(want) - set(flat_sh))}, unexpected {sorted(set(flat_sh) - set(want))}"
            )
    target = unflatten(
        {p: jax.ShapeDtypeStruct(w.shape, w.dtype, sharding=flat_sh[p]) for p, w in want.items()}
    )
    try:
        with ocp.StandardCheckpointer() as ckptr:
            params = ckptr.restore(path / PARAMS_DIR, target)
    except Exception as e:  # missing / truncated array files surface as assorted errors
        raise ExportError(f"corrupt params checkpoint {path / PARAMS_DIR}: {type(e).__name__}: {e}") from None
    return params, model_config, metadata
