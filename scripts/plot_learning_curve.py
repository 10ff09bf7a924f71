#!/usr/bin/env python3
"""Draw a mempose-train history (``--log`` JSON lines) as a learning-curve PNG.

Top: the weighted loss terms (pose, nocs, rec, total) against iterations, log scale. Bottom: the
held-out metrics the run logged with ``--val-data`` (median rotation error per class, degrees, and the
mean share within 10 degrees 5 cm and 5 degrees 2 cm, regressed and, where the log has them, with the
umeyama pose solver). Several logs may be given (one line style each).

    .venv/bin/python scripts/plot_learning_curve.py models/tiny_next.train.log.jsonl models/tiny_700.train.log.jsonl -o out/curve.png
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

LOSS_TERMS = ("total", "pose", "nocs", "rec")


def read_history(path: Path) -> list[dict]:
    records = []
    with open(path, encoding="utf-8") as handle:
        for number, line in enumerate(handle, 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except ValueError:
                raise SystemExit(f"{path}:{number}: not a JSON line") from None
            if not isinstance(record, dict) or "iter" not in record:
                raise SystemExit(f"{path}:{number}: not a mempose-train history record")
            records.append(record)
    return records


def series(records: list[dict], key: str) -> tuple[list[float], list[float]]:
    xs, ys = [], []
    for record in records:
        value = record.get(key)
        if isinstance(value, (int, float)) and math.isfinite(value):
            xs.append(record["iter"])
            ys.append(value)
    return xs, ys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("logs", nargs="+", type=Path, help="mempose-train --log files")
    parser.add_argument("-o", "--out", type=Path, required=True, help="PNG to write (a new file, or --overwrite)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out PNG")
    parser.add_argument("--title", default=None)
    args = parser.parse_args(argv)
    if args.out.suffix.lower() != ".png":
        parser.error(f"{args.out}: the output must be a .png file")
    if os.path.lexists(args.out) and not (args.overwrite and args.out.is_file() and not args.out.is_symlink()):
        print(f"plot_learning_curve: {args.out} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    for log in args.logs:
        if not log.is_file():
            print(f"plot_learning_curve: {log}: not found", file=sys.stderr)
            return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    histories = [(log, read_history(log)) for log in args.logs]
    fig, (ax_loss, ax_rot, ax_acc) = plt.subplots(3, 1, figsize=(9, 11), sharex=True)
    styles = ["-", "--", ":", "-."]
    for index, (log, records) in enumerate(histories):
        style = styles[index % len(styles)]
        tag = log.stem if len(histories) > 1 else ""
        for term in LOSS_TERMS:
            xs, ys = series(records, term)
            if xs:
                ax_loss.plot(xs, ys, style, label=f"{term} {tag}".strip())
        classes = sorted({k[len("val_rot_med_"):] for r in records for k in r if k.startswith("val_rot_med_")})
        for name in classes:
            xs, ys = series(records, f"val_rot_med_{name}")
            ax_rot.plot(xs, ys, style, marker=".", label=f"{name} {tag}".strip())
        for key, label in (("val_10d5cm", "10°5cm"), ("val_5d2cm", "5°2cm"),
                           ("val_umeyama_10d5cm", "10°5cm umeyama"), ("val_umeyama_5d2cm", "5°2cm umeyama")):
            xs, ys = series(records, key)
            if xs:
                ax_acc.plot(xs, ys, style, marker=".", label=f"{label} {tag}".strip())
    ax_loss.set_yscale("log")
    ax_loss.set_ylabel("loss (unweighted terms, total weighted)")
    ax_rot.set_ylabel("held-out median rotation error (deg)")
    ax_acc.set_ylabel("held-out share within (%), GT masks")
    ax_acc.set_xlabel("iteration")
    for ax in (ax_loss, ax_rot, ax_acc):
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, ncol=3)
    fig.suptitle(args.title or ", ".join(str(log) for log, _ in histories), fontsize=10)
    fig.tight_layout()
    temp = args.out.with_name(f".{args.out.name}.{os.getpid()}.tmp.png")
    fig.savefig(temp, dpi=90)
    os.replace(temp, args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
