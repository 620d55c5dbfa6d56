"""Parameter table of a model variant, from `jax.eval_shape` (nothing is allocated).

python -m sketcher_jax.models --variant pi0
"""

from __future__ import annotations

import argparse
import math

import flax.linen as nn
import jax

from sketcher_jax.models.config import VARIANTS, get_model_config
from sketcher_jax.models.model import SketcherModel
from sketcher_jax.models.sketcher import param_group

COMPONENTS = {
    "vision (img)": lambda path: param_group(path) == "vision",
    "backbone (llm, stream 0)": lambda path: param_group(path) == "llm",
    "action expert (llm, stream 1)": lambda path: path[0] == "llm" and param_group(path) == "expert",
    "action head": lambda path: path[0] not in ("img", "llm"),
}


def parameter_table(variant: str) -> list[tuple[str, int]]:
    """[(component, number of parameters)] for `variant`."""
    abstract = nn.unbox(SketcherModel(get_model_config(variant)).abstract_params())
    counts = dict.fromkeys(COMPONENTS, 0)
    for keypath, leaf in jax.tree_util.tree_leaves_with_path(abstract):
        path = tuple(str(getattr(k, "key", k)) for k in keypath)
        name = next(n for n, match in COMPONENTS.items() if match(path))
        counts[name] += math.prod(leaf.shape)
    return list(counts.items())


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Parameter table of an Action-Sketcher variant.")
    ap.add_argument("--variant", default="pi0", choices=sorted(VARIANTS))
    args = ap.parse_args(argv)
    rows = parameter_table(args.variant)
    width = max(len(n) for n, _ in rows)
    print(f"variant: {args.variant}")
    for name, n in rows:
        print(f"{name:<{width}}  {n:>15,}")
    print(f"total: {sum(n for _, n in rows)}")


if __name__ == "__main__":
    main()
