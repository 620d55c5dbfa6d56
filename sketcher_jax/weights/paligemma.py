"""big_vision PaliGemma `.npz` weights (e.g. `pt_224.npz`): vision tower + Gemma backbone.

The file is a flat `np.savez` of the big_vision PaliGemma params with '/'-joined keys under `params/`:
`params/img/...` (SigLIP, scanned `Transformer/encoderblock`) and `params/llm/...` (Gemma, scanned
`layers`, single stream). These are openpi's `PaliGemma/...` paths with `params/` for `PaliGemma/`
(openpi's own `PaliGemmaWeightLoader` reads the same file that way), so the import reuses the openpi
table; the action expert and the action head do not exist in PaliGemma and are freshly initialised from
`seed` (reported as such). Half-precision files (`*.bf16.npz`) store bfloat16 as raw 2-byte values
(numpy dtype `V2`), which are read back as bfloat16.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import ml_dtypes
import numpy as np

from sketcher_jax.models.config import ModelConfig
from sketcher_jax.weights import mapping
from sketcher_jax.weights.mapping import ImportReport, WeightsError

NEW_IN_PI0 = {
    "expert": "action expert: not in PaliGemma (freshly initialised)",
    "action head": "action head: not in PaliGemma (freshly initialised)",
}


def _as_array(x: np.ndarray) -> np.ndarray:
    if x.dtype.kind == "V" and x.dtype.itemsize == 2:
        return x.view(ml_dtypes.bfloat16)
    return x


def read_paligemma_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Flat {openpi path ('PaliGemma/...'): array} of a big_vision PaliGemma `.npz`."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"no PaliGemma weights at {path}: not a file")
    try:
        with np.load(path, allow_pickle=False) as z:
            flat = {k: _as_array(z[k]) for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise WeightsError(f"corrupt PaliGemma npz {path}: {type(e).__name__}: {e}") from None
    if flat and all(k.startswith("params/") for k in flat):
        flat = {k[len("params/") :]: v for k, v in flat.items()}
    bad = sorted(k for k in flat if not k.startswith(("img/", "llm/")))
    if bad:
        raise WeightsError(
            f"{path} is not a big_vision PaliGemma npz: keys outside params/img and params/llm:\n    "
            + "\n    ".join(bad)
        )
    return {f"PaliGemma/{k}": v for k, v in flat.items()}


def import_paligemma(
    path: str | os.PathLike, config: ModelConfig, *, seed: int = 0
) -> tuple[dict, ImportReport]:
    """Our params for `config`: vision + backbone from the npz, expert + action head initialised (seed)."""
    source = read_paligemma_npz(path)
    return mapping.from_openpi(
        source,
        config,
        source_name=f"PaliGemma npz {Path(path)}",
        expect_missing=lambda p: NEW_IN_PI0.get(mapping.component(p)),
        seed=seed,
    )
