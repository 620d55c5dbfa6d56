"""Params-only export of a training run: `python -m train.export --workdir DIR --out DIR2 [--bf16] [--ema]`.

Reads the newest readable checkpoint of DIR, writes `sketcher_jax.checkpoints` export format at DIR2
(params + model_config.json + metadata.json) and copies the run's inference assets (tokenizer,
norm stats, training config) into DIR2/assets. The export holds no sharding: it loads onto any
number of devices (`checkpoints.load_export(path, shardings=...)`).
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

from sketcher_jax import checkpoints, cli
from sketcher_jax.models import ModelConfig

ASSETS = ("tokenizer.model", "norm_stats.json", "config.json")


def latest_params(workdir: Path, *, ema: bool = False) -> tuple[dict, int]:
    """(params, step) of the newest checkpoint under workdir/checkpoints that restores."""
    directory = workdir / "checkpoints"
    if not directory.is_dir():
        raise FileNotFoundError(f"{workdir} holds no checkpoints/ directory: not a training workdir")
    with ocp.CheckpointManager(directory) as manager:
        for step in sorted(manager.all_steps(), reverse=True):
            try:
                restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
            except Exception as e:  # corrupt / partial: fall back like training does
                print(f"warning: checkpoint {step} unreadable ({type(e).__name__}); trying the previous one")
                continue
            state = restored.state
            key = "ema_params" if ema else "params"
            if state.get(key) is None:
                raise checkpoints.ExportError(
                    f"checkpoint {step} has no {key} (train with optimizer.ema_decay > 0 for --ema)"
                )
            return state[key], step
    raise FileNotFoundError(f"no readable checkpoint in {directory}")


def export(
    workdir: str | Path, out: str | Path, *, bf16: bool = False, ema: bool = False, overwrite: bool = False
) -> Path:
    workdir = Path(workdir).expanduser().absolute()
    config_file = workdir / "assets" / "model_config.json"
    if not config_file.exists():
        raise FileNotFoundError(f"{config_file} is missing: was {workdir} written by train.main?")
    mcfg = ModelConfig.from_dict(json.loads(config_file.read_text()))
    params, step = latest_params(workdir, ema=ema)
    if bf16:
        mcfg = mcfg.replace(param_dtype="bfloat16")
        params = jax.tree.map(lambda x: jnp.asarray(x, jnp.bfloat16), params)
    out = checkpoints.save_export(
        out, params, mcfg, extra={"source": str(workdir), "step": step, "ema": ema}, overwrite=overwrite
    )
    (out / "assets").mkdir(exist_ok=True)
    for name in ASSETS:
        src = workdir / "assets" / name
        if src.exists():
            shutil.copy2(src, out / "assets" / name)
    return out


def main(argv=None) -> int:
    ap = cli.ArgumentParser(prog="train.export", description="Params-only export of a training run.")
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--bf16", action="store_true", help="store parameters in bfloat16")
    ap.add_argument("--ema", action="store_true", help="export the EMA parameters")
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)
    cli.setup(args.verbosity, args.compile_cache)

    def run() -> None:
        path = export(args.workdir, args.out, bf16=args.bf16, ema=args.ema, overwrite=args.overwrite)
        print(f"exported to {path}")

    return cli.guard(ap.prog, run, (checkpoints.ExportError,))


if __name__ == "__main__":
    sys.exit(main())
