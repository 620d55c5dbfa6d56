"""openpi checkpoints: read the `params` item, import it, and write our params back in openpi's layout.

openpi keeps inference params as an Orbax PyTree checkpoint whose single top-level key is `params`:
training writes `<checkpoint_dir>/<step>/params/` and the released checkpoints
(`gs://openpi-assets/checkpoints/<model>/params`) have the same layout; `restore_params` in openpi reads
it. Trees saved from an NNX `State` end every leaf path with `value`, which is stripped. `--params`
may name that `params/` directory or its parent.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from sketcher_jax import checkpoints
from sketcher_jax.atomic import atomic_directory
from sketcher_jax.models.config import ModelConfig
from sketcher_jax.weights import mapping
from sketcher_jax.weights.mapping import ImportReport, WeightsError

_ORBAX_MARKERS = ("_METADATA", "_CHECKPOINT_METADATA", "manifest.ocdbt", "checkpoint")


def _is_orbax_dir(path: Path) -> bool:
    return any((path / m).exists() for m in _ORBAX_MARKERS)


def resolve_params_dir(path: str | os.PathLike) -> Path:
    """The Orbax `params` checkpoint directory of an openpi checkpoint (given it or its parent)."""
    path = Path(path)
    if not path.is_dir():
        raise WeightsError(f"no openpi checkpoint at {path}: not a directory")
    if not _is_orbax_dir(path) and (path / "params").is_dir():
        path = path / "params"
    if not _is_orbax_dir(path):
        raise WeightsError(f"{path} is not an Orbax checkpoint (no {' / '.join(_ORBAX_MARKERS[:3])})")
    return path


def read_openpi_params(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Flat {openpi path: numpy array} of the `params` item (the NNX `value` suffix stripped)."""
    params_dir = resolve_params_dir(path)
    try:
        with ocp.PyTreeCheckpointer() as ckptr:
            md = ckptr.metadata(params_dir)
            item_md = getattr(md, "item_metadata", md)  # StepMetadata (orbax >= 0.11) or the tree itself
            tree = getattr(item_md, "tree", item_md)
            if not isinstance(tree, Mapping) or "params" not in tree:
                keys = sorted(tree) if isinstance(tree, Mapping) else type(tree).__name__
                raise WeightsError(f"{params_dir} is not an openpi params checkpoint: top-level keys {keys}")
            item = {"params": tree["params"]}
            restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), item)
            restored = ckptr.restore(
                params_dir, args=ocp.args.PyTreeRestore(item=item, restore_args=restore_args)
            )
    except WeightsError:
        raise
    except Exception as e:  # Orbax raises assorted types for unreadable checkpoints
        raise WeightsError(f"cannot read openpi checkpoint {params_dir}: {type(e).__name__}: {e}") from None
    return mapping.strip_nnx_value({p: np.asarray(v) for p, v in mapping.flatten(restored["params"]).items()})


def import_openpi(
    path: str | os.PathLike, config: ModelConfig, *, allow_partial: bool = False, seed: int = 0
) -> tuple[dict, ImportReport]:
    """Our params for `config` from an openpi checkpoint, and the report of every leaf."""
    source = read_openpi_params(path)
    return mapping.from_openpi(
        source,
        config,
        source_name=f"openpi checkpoint {resolve_params_dir(path)}",
        allow_partial=allow_partial,
        seed=seed,
    )


def write_openpi_params(out: str | os.PathLike, tree: Mapping, *, overwrite: bool = False) -> Path:
    """Writes `{"params": tree}` as an Orbax PyTree checkpoint at `out/params` (openpi's layout),
    atomically (temporary sibling, then rename). Returns the params directory."""
    out = Path(out).absolute()
    if out.exists() and not overwrite:
        raise WeightsError(f"{out} already exists (pass --overwrite to replace it)")
    with atomic_directory(out) as tmp:
        with ocp.PyTreeCheckpointer() as ckptr:
            ckptr.save(tmp / "params", {"params": dict(tree)})
    return out / "params"


def export_openpi(export_dir: str | os.PathLike, out: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Our export (checkpoints.save_export) -> openpi params checkpoint at `out/params`."""
    params, config, _ = checkpoints.load_export(export_dir)
    tree = mapping.to_openpi(params, config)
    return write_openpi_params(out, tree, overwrite=overwrite)
