#!/usr/bin/env python3
"""The memory ablation as a markdown table: ``mempose-eval --json`` files grouped by row label.

    .venv/bin/python scripts/ablation_table.py "none=out/a/nomem_s0.json,out/a/nomem_s1.json" \\
        "frozen=out/a/frozen_s0.json,out/a/frozen_s1.json" "updating=out/a/update_s0.json"

Each argument is ``LABEL=FILE[,FILE...]``, one file per seed. A row gives the mean over its seeds of
every NOCS metric (AP in %) and, with two or more seeds, the seeds' min-max under it; then the recall
within 10deg5cm (``pose_recall``: the share of objects, which unlike the AP does not depend on how tied
scores are ordered; "-" where a file has none), and last the lowest class's 10deg5cm AP (the issue's
"every class at least 25"). ``--class-recall camera,mug`` adds those classes' recall within 10deg5cm;
``--first-column model`` names the row labels' column (default "memory"), e.g. for rows of one model's
point-sampling seeds (scripts/sampling_spread.sh). Only JSON is read, capped in
size; a file that is not a mempose-eval result is a one-line error, exit 2.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from mempose.cli_common import OneLineParser, UsageError, run_cli

METRICS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm")
MAX_METRICS_BYTES = 1 << 20  # a mempose-eval --json file is a few KB


def read_metrics(path: Path) -> dict:
    try:
        if path.stat().st_size > MAX_METRICS_BYTES:
            raise UsageError(f"{path}: larger than {MAX_METRICS_BYTES} bytes, not a mempose-eval result")
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UsageError(f"{path}: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UsageError(f"{path}: not JSON ({exc})") from None
    if not (isinstance(data, dict) and isinstance(data.get("mean"), dict) and isinstance(data.get("per_class"), dict)
            and all(isinstance(data["mean"].get(m), (int, float)) for m in METRICS)):
        raise UsageError(f"{path}: not a mempose-eval --json result (no mean {', '.join(METRICS)})")
    values = [data["mean"][m] for m in METRICS] + [c.get("10deg5cm") for c in data["per_class"].values()]
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
        raise UsageError(f"{path}: a metric is missing or not finite")
    return data


def recall_10deg5cm(result: dict, category: str | None = None) -> float | None:
    """The share of objects within 10deg5cm (the mean over classes, or one class's), or None for a result
    written before it was recorded or without that class."""
    recall = result.get("pose_recall") or {}
    value = (recall.get("mean") if category is None else recall.get("per_class", {}).get(category)) or {}
    value = value.get("10deg5cm")
    return value if isinstance(value, (int, float)) and math.isfinite(value) else None


def parse_row(text: str) -> tuple[str, list[Path]]:
    label, sep, files = text.partition("=")
    if not sep or not label.strip() or not files.strip():
        raise UsageError(f"{text!r}: expected LABEL=FILE[,FILE...]")
    return label.strip(), [Path(f) for f in files.split(",") if f]


def table(rows: list[tuple[str, list[dict]]], class_recall: tuple[str, ...] = (),
          first_column: str = "memory") -> list[str]:
    lines = [f"| {first_column} | seeds | " + " | ".join(METRICS) + " | recall 10deg5cm | "
             + "".join(f"{name} recall 10deg5cm | " for name in class_recall) + "lowest class 10deg5cm |",
             "|---|---:|" + "---:|" * (len(METRICS) + 2 + len(class_recall))]
    for label, results in rows:
        columns = [[r["mean"][m] for r in results] for m in METRICS]
        for category in (None, *class_recall):
            recalls = [recall_10deg5cm(r, category) for r in results]
            columns.append(recalls if None not in recalls else None)
        worst = [min(r["per_class"].values(), key=lambda c: c["10deg5cm"]) for r in results]
        worst_names = [min(r["per_class"], key=lambda n: r["per_class"][n]["10deg5cm"]) for r in results]
        columns.append([w["10deg5cm"] for w in worst])
        cells = []
        for values in columns:
            if values is None:
                cells.append("-")
                continue
            mean = sum(values) / len(values)
            cells.append(f"{mean:.1f}" + (f" ({min(values):.1f}-{max(values):.1f})" if len(values) > 1 else ""))
        cells[-1] += " " + "/".join(sorted(set(worst_names)))
        lines.append(f"| {label} | {len(results)} | " + " | ".join(cells) + " |")
    return lines


def main(argv: list[str] | None = None) -> int:
    return run_cli("ablation_table.py", lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    parser = OneLineParser(prog="ablation_table.py", description=__doc__.splitlines()[0])
    parser.add_argument("rows", nargs="+", help="LABEL=FILE[,FILE...] (one mempose-eval --json file per seed)")
    parser.add_argument("--class-recall", default="", metavar="CLASS[,CLASS...]",
                        help="also these classes' recall within 10deg5cm ('-' where a file has none)")
    parser.add_argument("--first-column", default="memory", metavar="NAME", help="header of the label column")
    args = parser.parse_args(argv)
    class_recall = tuple(name.strip() for name in args.class_recall.split(",") if name.strip())
    rows = [(label, [read_metrics(p) for p in paths]) for label, paths in map(parse_row, args.rows)]
    print("\n".join(table(rows, class_recall, args.first_column)))
    return 0

if __name__ == "__main__":
    sys.exit(main())
