"""Mean (std over seeds) tables from test rows (`eval.jsonl` of a run, `python -m eirm_jax.evaluate`
output), in the layout of the paper's Table IV: method x level, SR / CR / AV / MV.

    python experiments/tables.py eirm=runs/eirm/eval.jsonl sac=runs/sac/eval.jsonl [--scene office]

Each file's rows of its last step are used (a run's final evaluation); a label without `=` is the
file's parent directory name. Rows of other scenes than --scene are skipped when rows name one.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

METRICS = ("success_rate", "collision_rate", "average_velocity", "max_velocity")
HEADS = {"success_rate": "SR", "collision_rate": "CR", "average_velocity": "AV (m/s)",
         "max_velocity": "MV (m/s)", "alert_rate": "alert", "ct_s": "CT (s)"}


def read_rows(path: str | pathlib.Path, scene: str | None = None, last_step: bool = True
              ) -> list[dict]:
    """Test rows of one file; with `last_step`, only those of the file's last evaluated step."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file of test rows")
    rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    if scene is not None:
        rows = [r for r in rows if r.get("scene", scene) == scene]
    if last_step and rows and "step" in rows[0]:
        step = max(r["step"] for r in rows)
        rows = [r for r in rows if r["step"] == step]
    return rows


def summarize(rows: list[dict], metrics=METRICS) -> dict[str, dict]:
    """{noise level: {metric: (mean, std over seeds, number of seeds)}}. Std is the population
    std (ddof 0) of the per-seed values; one seed gives std 0."""
    out: dict[str, dict] = {}
    for noise in sorted({r["noise"] for r in rows}):
        sel = [r for r in rows if r["noise"] == noise]
        out[noise] = {}
        for m in metrics:
            vals = np.asarray([r[m] for r in sel if r.get(m) is not None], float)
            if vals.size:
                out[noise][m] = (float(vals.mean()), float(vals.std()), int(vals.size))
    return out


def markdown(tables: dict[str, dict[str, dict]], metrics=METRICS,
             paper: dict | None = None) -> str:
    """One markdown table: a row per (method, level). `paper[method][level][metric]`, when given,
    is printed beside ours as `ours (paper)`."""
    lines = ["| method | level | seeds | " + " | ".join(HEADS.get(m, m) for m in metrics) + " |",
             "|---|---|---|" + "---|" * len(metrics)]
    for method, levels in tables.items():
        for noise, vals in levels.items():
            cells = []
            for m in metrics:
                if m not in vals:
                    cells.append("-")
                    continue
                mean, std, _ = vals[m]
                cell = f"{mean:.2f} ({std:.2f})"
                ref = (paper or {}).get(method, {}).get(noise, {}).get(m)
                if ref is not None:
                    cell += f" [paper {ref:.2f}]"
                cells.append(cell)
            n = max((v[2] for v in vals.values()), default=0)
            lines.append(f"| {method} | {noise} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="+", help="LABEL=PATH or PATH")
    ap.add_argument("--scene", default=None)
    ap.add_argument("--alert", action="store_true", help="add the alert-rate column")
    args = ap.parse_args(argv)
    metrics = METRICS + (("alert_rate",) if args.alert else ())
    tables = {}
    for spec in args.files:
        label, _, path = spec.rpartition("=")
        label = label or pathlib.Path(path).parent.name
        try:
            tables[label] = summarize(read_rows(path, args.scene), metrics)
        except (FileNotFoundError, KeyError, json.JSONDecodeError) as e:
            print(f"error: {spec}: {e}", file=sys.stderr)
            return 2
    print(markdown(tables, metrics), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
