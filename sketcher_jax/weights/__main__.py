"""Command line: import openpi / PaliGemma weights into our export format, export back to openpi.

    python -m sketcher_jax.weights import-openpi --params DIR --out EXPORT [--variant pi0] [--allow-partial]
    python -m sketcher_jax.weights import-paligemma --npz FILE --out EXPORT [--variant pi0] [--seed S]
    python -m sketcher_jax.weights export-openpi --params EXPORT --out DIR
    python -m sketcher_jax.weights table [--variant pi0]

`--set FIELD=VALUE` (repeatable) overrides a scalar ModelConfig field of the variant (e.g.
`--set action_horizon=10`, `--set param_dtype=bfloat16`). Errors exit with status 2 and list every
offending path.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from sketcher_jax import checkpoints
from sketcher_jax.models.config import VARIANTS, ModelConfig, get_model_config
from sketcher_jax.weights import mapping, openpi, paligemma


def _config(variant: str, overrides: list[str]) -> ModelConfig:
    config = get_model_config(variant)
    fields = {f.name: f for f in dataclasses.fields(ModelConfig)}
    changes = {}
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or key not in fields or key in ("vision", "backbone", "expert"):
            scalars = sorted(k for k in fields if k not in ("vision", "backbone", "expert"))
            raise SystemExit(f"--set expects FIELD=VALUE with FIELD one of {scalars}, got {item!r}")
        current = getattr(config, key)
        if isinstance(current, bool):
            if raw.lower() not in ("true", "false", "1", "0"):
                raise SystemExit(f"--set {key}: expected true/false, got {raw!r}")
            changes[key] = raw.lower() in ("true", "1")
        elif isinstance(current, int):
            changes[key] = int(raw)
        else:
            changes[key] = raw
    return config.replace(**changes)


def _provenance(kind: str, source: Path, args, config: ModelConfig, report: mapping.ImportReport) -> dict:
    return {
        "source": {"kind": kind, "path": str(source.absolute())},
        "variant": args.variant,
        "overrides": list(args.set),
        "seed": args.seed,
        "import": report.to_dict(),
    }


def cmd_import_openpi(args) -> None:
    config = _config(args.variant, args.set)
    params, report = openpi.import_openpi(
        args.params, config, allow_partial=args.allow_partial, seed=args.seed
    )
    print(report.summary())
    out = checkpoints.save_export(
        args.out,
        params,
        config,
        extra=_provenance("openpi", Path(args.params), args, config, report),
        overwrite=args.overwrite,
    )
    print(f"wrote export {out}")


def cmd_import_paligemma(args) -> None:
    config = _config(args.variant, args.set)
    params, report = paligemma.import_paligemma(args.npz, config, seed=args.seed)
    print(report.summary())
    out = checkpoints.save_export(
        args.out,
        params,
        config,
        extra=_provenance("paligemma", Path(args.npz), args, config, report),
        overwrite=args.overwrite,
    )
    print(f"wrote export {out}")


def cmd_export_openpi(args) -> None:
    out = openpi.export_openpi(args.params, args.out, overwrite=args.overwrite)
    print(f"wrote openpi params checkpoint {out} (openpi: CheckpointWeightLoader / restore_params)")


def cmd_table(args) -> None:
    config = _config(args.variant, args.set)
    layout = mapping.openpi_layout(config)
    ours = mapping.our_abstract(config.replace(scan=True))
    print(f"variant {args.variant}: {len(mapping.TABLE)} table entries")
    for e in mapping.TABLE:
        t = f"  [{e.transform.name}]" if e.transform else ""
        print(f"  {e.openpi} {tuple(layout[e.openpi].shape)} -> {e.ours} {tuple(ours[e.ours].shape)}{t}")
    pi0 = dict(layout)
    pi05 = mapping.openpi_pi05_layout(config)
    pg = {
        p: v
        for p, v in layout.items()
        if mapping.component(mapping.BY_OPENPI[p].ours) in ("vision", "backbone")
    }
    runs = [
        ("openpi pi0", dict(source=pi0)),
        ("openpi pi0.5 (--allow-partial)", dict(source=pi05, allow_partial=True)),
        (
            "PaliGemma npz",
            dict(source=pg, expect_missing=lambda p: paligemma.NEW_IN_PI0.get(mapping.component(p))),
        ),
    ]
    for name, kw in runs:
        _, report = mapping.from_openpi(kw.pop("source"), config, source_name=name, dry_run=True, **kw)
        print(report.summary())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sketcher_jax.weights", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)

    def common(p, *, seed=True):
        p.add_argument("--variant", default="pi0", choices=sorted(VARIANTS))
        p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
        if seed:
            p.add_argument("--seed", type=int, default=0, help="seed of freshly initialised leaves")

    p = sub.add_parser("import-openpi", help="openpi params checkpoint -> our export")
    p.add_argument("--params", required=True, help="openpi <checkpoint>/params directory (or its parent)")
    p.add_argument("--out", required=True)
    p.add_argument(
        "--allow-partial", action="store_true", help="drop unusable leaves (pi0.5, LoRA); init missing"
    )
    p.add_argument("--overwrite", action="store_true")
    common(p)
    p.set_defaults(fn=cmd_import_openpi)

    p = sub.add_parser(
        "import-paligemma", help="big_vision PaliGemma .npz -> our export (expert + head fresh)"
    )
    p.add_argument("--npz", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--overwrite", action="store_true")
    common(p)
    p.set_defaults(fn=cmd_import_paligemma)

    p = sub.add_parser("export-openpi", help="our export -> openpi params checkpoint (DIR/params)")
    p.add_argument("--params", required=True, help="our export directory")
    p.add_argument("--out", required=True)
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(fn=cmd_export_openpi)

    p = sub.add_parser("table", help="print the mapping table and leaf counts (eval_shape, no weights)")
    common(p, seed=False)
    p.set_defaults(fn=cmd_table)

    args = ap.parse_args(argv)
    try:
        args.fn(args)
    except (mapping.WeightsError, checkpoints.ExportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
