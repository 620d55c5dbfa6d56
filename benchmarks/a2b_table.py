"""The ablation table and chart of a `benchmarks/gpu_a2b.sh` run, in `train.experiment`'s format.

gpu_a2b.sh trains its rows side by side on one GPU and leaves one `mjx_envs.evaluate` result per row and
task (`eval_<row>_<task>.json` in its output folder). This puts those results where `train.experiment`
keeps its own (`<out>/eval/<row>/<task>.json`, under the experiment's row names) and writes the same
`table.json`, `table.md` and `chart.png`, so both ways of running the ablations report alike.

    python benchmarks/a2b_table.py runs/gpu25/call3/o --out runs/gpu25/table \\
        --chart docs/closed_loop_small_h100.png --steps 4000 --episodes 800

Rows whose name is not one of `train.experiment.ROWS` (after `RENAMED`) are listed and left out of the
table (e.g. `full_int8`, `no_spatial_grounded`: an evaluation option on another row's export).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from train import experiment  # noqa: E402

RENAMED = {
    "no_sketch_image": "no_sketch_trained",
    "hitl_target": "hitl_oracle_target",
}  # gpu_a2b.sh's row name -> the experiment's


def collect(src: Path, out: Path) -> tuple[dict, set[int], list[str]]:
    """Copies src's eval_<row>_<task>.json into out/eval/<row>/<task>.json; returns ({task: num_envs},
    the evaluation seeds, the names of the results left out)."""
    tasks: dict[str, int] = {}
    seeds, left_out = set(), []
    for path in sorted(src.glob("eval_*.json")):
        m = json.loads(path.read_text())
        task = m["task"]
        name = path.stem.removeprefix("eval_")
        if not name.endswith(f"_{task}"):
            left_out.append(path.name)
            continue
        row = RENAMED.get(name := name.removesuffix(f"_{task}"), name)
        if row not in experiment.ROWS:
            left_out.append(path.name)
            continue
        dest = out / "eval" / row / f"{task}.json"
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, dest)
        tasks[task] = max(tasks.get(task, 0), m["num_envs"])
        seeds.add(m["seed"])
    return tasks, seeds, left_out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", type=Path, help="gpu_a2b.sh's output folder (the eval_*.json files)")
    ap.add_argument(
        "--out", type=Path, required=True, help="table.json, table.md, chart.png and eval/ go here"
    )
    ap.add_argument("--chart", type=Path, default=None, help="also copy chart.png here")
    ap.add_argument("--variant", default="small")
    ap.add_argument("--steps", type=int, default=4000, help="stage-3 updates (for the chart's caption)")
    ap.add_argument("--episodes", type=int, default=800, help="training episodes per task (caption)")
    a = ap.parse_args(argv)
    tasks, seeds, left_out = collect(a.src, a.out)
    if not tasks:
        ap.error(f"no eval_<row>_<task>.json of a table row in {a.src}")
    if len(seeds) > 1:
        ap.error(f"the rows in {a.src} were evaluated on different layouts (seeds {sorted(seeds)})")
    spec = {
        "variant": a.variant,
        "tasks": sorted(tasks),
        "steps": a.steps,
        "episodes": a.episodes,
        "num_envs": max(tasks.values()),
        "eval_seed": seeds.pop(),
        "curriculum": False,  # gpu_a2b.sh's own stages (0 -> 1 -> 3) are in its log, not in this caption
    }
    experiment.write_table(a.out, spec, missing="not run")
    print((a.out / "table.md").read_text())
    if left_out:
        print("not in the table:", ", ".join(left_out))
    if a.chart:
        a.chart.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(a.out / "chart.png", a.chart)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
