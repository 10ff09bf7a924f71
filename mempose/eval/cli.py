"""``mempose-eval RESULTS [--protocol {nocs,housecat6d,wild6d} | --categories NAME|FILE]
[--json OUT [--overwrite]] [--iou {original,corrected}] [--skip-bad] [--quiet]``.

RESULTS is a directory searched recursively for ``*.pkl`` (sorted), or one pickle holding a
per-image result dict or a list of them (NOCS result format, ``docs/data_formats.md``). Prints a
markdown table (rows: mean, then each class of the protocol; columns in percent) with the counts of
images and instances. ``--protocol`` (:mod:`mempose.eval.protocols`) picks the benchmark: ``nocs``
(default: the six NOCS classes, IoU25, IoU50, IoU75, 5°2cm, 5°5cm, 10°2cm, 10°5cm), ``housecat6d``
(its ten classes and symmetric classes, the same seven columns) or ``wild6d`` (its five classes;
IoU50, 5°2cm, 5°5cm, 10°2cm, 10°5cm; the corrected IoU unless ``--iou`` says otherwise).
``--categories`` instead scores the classes of a category set (a built-in name or a user's JSON file,
:mod:`mempose.categories`) with its symmetric classes and the seven columns. Class ids in the pickles are
those of the protocol's category set. ``--json OUT`` writes
``{"mean": {...}, "per_class": {"bottle": {...}, ...}}`` with the table's keys (``IoU25 ...
10deg5cm``) in percent (NaN as null; under any protocol but nocs ``"protocol": NAME`` and
``"category_set": "NAME vN"`` come first), then ``"pose_recall"`` (the same layout, the pose columns:
the share of the pose-evaluated GT objects within each threshold, which does not depend on the scores)
and ``"tied_score_classes"``, atomically; an existing OUT is replaced only with
``--overwrite``. When all predictions of a class have one score (ground-truth masks), its pose APs
depend on how the sort orders ties, so the recall table is printed below the AP table.
``--quiet`` prints the table alone; a bar over the pickles is drawn only when stderr
is a terminal.

Pickles are loaded with :func:`mempose.safe_pickle.load_data_pickle`: one that names anything but
containers, numbers, strings and NumPy arrays (``os.system`` ...) is refused, never run.

Exit status: 0 evaluated, 2 usage error or bad input (unreadable / corrupt / refused pickle, missing
key, empty directory, an existing ``--json`` file without ``--overwrite``), one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mempose.atomic import atomic_write_bytes
from mempose.categories import CategorySetError, get_category_set
from mempose.cli_common import OneLineParser, UsageError, add_output_flags, add_version, progress_enabled, run_cli
from mempose.eval.iou import IOU_VARIANTS
from mempose.eval.metrics import ResultFormatError, validate_result
from mempose.eval.protocols import PROTOCOL_NAMES, evaluate_protocol, get_protocol, protocol_of_category_set
from mempose.safe_pickle import DataPickleError, load_data_pickle

__all__ = ["build_parser", "format_table", "load_results", "main", "table_to_json"]

_HEADERS = {"IoU25": "IoU25", "IoU50": "IoU50", "IoU75": "IoU75", "5deg2cm": "5°2cm",
            "5deg5cm": "5°5cm", "10deg2cm": "10°2cm", "10deg5cm": "10°5cm"}


def _read_pickle(path: Path) -> Any:
    try:
        return load_data_pickle(path, "results")
    except DataPickleError as exc:
        message = str(exc) if exc.refused else f"{path}: cannot read pickle ({exc.reason})"
        raise ResultFormatError(message) from None


def _dicts_in(path: Path, payload: Any) -> list[tuple[str, Any]]:
    """(source name, entry) pairs of one pickle's payload: a dict, or a list / tuple of dicts."""
    if isinstance(payload, dict):
        return [(str(path), payload)]
    if isinstance(payload, (list, tuple)):
        return [(f"{path}[{i}]", entry) for i, entry in enumerate(payload)]
    raise ResultFormatError(f"{path}: expected a result dict or a list of them, got {type(payload).__name__}")


def load_results(
    path: str | Path, skip_bad: bool = False, report: Callable[[str], None] | None = None, progress: bool = False
) -> tuple[list[dict], list[str]]:
    """Read and validate result pickles.

    Args:
        path: a directory (every ``*.pkl`` below it, sorted by path) or one pickle file.
        skip_bad: report and skip an unreadable file or an invalid dict instead of raising.
        report: where skip messages go (default: stderr).
        progress: draw a bar over the files on stderr.

    Returns:
        ``(results, sources)``: the valid dicts, unmodified, and a name for each
        (``file`` or ``file[i]`` for entries of a list).

    Raises:
        ResultFormatError: path missing, no pickles, nothing valid left, or (without ``skip_bad``)
            the first bad file / dict; the message names the file and the key.
    """
    path = Path(path)
    report = report or (lambda message: print(f"mempose-eval: {message}", file=sys.stderr))
    if path.is_dir():
        files = sorted(p for p in path.rglob("*.pkl") if p.is_file())
        if not files:
            raise ResultFormatError(f"{path}: no *.pkl result files found (searched recursively)")
    elif path.is_file():
        files = [path]
    else:
        raise ResultFormatError(f"{path}: no such file or directory")

    results, sources = [], []
    if progress:
        from tqdm import tqdm

        files = tqdm(files, desc="pickles", unit="file", dynamic_ncols=True, file=sys.stderr)
    for file in files:
        try:
            entries = _dicts_in(file, _read_pickle(file))
        except ResultFormatError as exc:
            if not skip_bad:
                raise
            report(f"skipped {exc}")
            continue
        for source, entry in entries:
            try:
                validate_result(entry, source)
            except ResultFormatError as exc:
                if not skip_bad:
                    raise
                report(f"skipped {exc}")
                continue
            results.append(entry)
            sources.append(source)
    if not results:
        raise ResultFormatError(f"{path}: no valid result dicts to evaluate")
    return results, sources


def _cell(value: float) -> str:
    return "NaN" if math.isnan(value) else f"{value:.1f}"


def format_table(evaluation: dict, key: str = "table") -> str:
    """Markdown table of :func:`~mempose.eval.metrics.evaluate`'s ``table`` (or another table of it,
    e.g. ``recall_table``; percent, 1 decimal), with the table's own columns in order."""
    table = evaluation[key]
    names = list(table["mean"])
    lines = [
        "| class | " + " | ".join(_HEADERS.get(n, n) for n in names) + " |",
        "|---|" + "---:|" * len(names),
        "| mean | " + " | ".join(_cell(table["mean"][n]) for n in names) + " |",
    ]
    for class_name, row in table["per_class"].items():
        lines.append(f"| {class_name} | " + " | ".join(_cell(row[n]) for n in names) + " |")
    return "\n".join(lines)


def table_to_json(table: dict, head: dict | None = None) -> dict:
    """The table with NaN replaced by None (JSON null); values stay in percent; ``head``'s keys first
    (the protocol's name and set)."""
    def clean(row: dict) -> dict:
        return {key: (None if math.isnan(value) else value) for key, value in row.items()}

    head = head or {}
    return {**head, "mean": clean(table["mean"]),
            "per_class": {name: clean(row) for name, row in table["per_class"].items()}}


PROG = "mempose-eval"


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Evaluation of NOCS-format result pickles under the REAL275 / CAMERA25 (NOCS / AG-Pose), "
                    "HouseCat6D or Wild6D protocol.",
    )
    parser.add_argument("results", help="directory searched recursively for *.pkl, or one result pickle")
    parser.add_argument("--protocol", choices=PROTOCOL_NAMES, default=None,
                        help="benchmark: its classes (class ids of its category set), columns and symmetric "
                             "classes; nocs: REAL275 / CAMERA25, housecat6d: HouseCat6D's 10 classes, "
                             "wild6d: Wild6D's 5 classes, IoU50 and the 4 pose columns (default: nocs)")
    parser.add_argument("--categories", default=None, metavar="NAME|FILE",
                        help="instead of --protocol: the classes of this category set (a built-in name or a "
                             "JSON file), its symmetric classes, the seven columns")
    parser.add_argument("--json", dest="json_out", default=None, metavar="OUT",
                        help="also write the table (percent, NaN as null) to this JSON file")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    parser.add_argument("--iou", choices=IOU_VARIANTS, default=None,
                        help="3D IoU: 'original' = the reference per-corner IoU of published tables; "
                             "'corrected' = camera-frame axis-aligned IoU (CATRE); nocs and housecat6d: the "
                             "pose columns are the same under both (pre-matched with the original IoU). "
                             "Default: the protocol's (original; wild6d: corrected, as Wild6D's evaluator)")
    parser.add_argument("--skip-bad", action="store_true",
                        help="report and skip unreadable pickles and invalid result dicts")
    add_output_flags(parser)
    add_version(parser)
    return parser


def _check_json_out(out: Path, overwrite: bool) -> None:
    """Usage errors of ``--json OUT``, found before any result is read."""
    if out.is_dir():
        raise ResultFormatError(f"--json {out}: is a directory")
    if (out.exists() or out.is_symlink()) and not overwrite:
        raise ResultFormatError(f"--json {out}: exists; pass --overwrite to replace it")


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    if args.protocol is not None and args.categories is not None:
        raise UsageError("give --protocol or --categories, not both")
    if args.categories is not None:
        try:
            protocol = protocol_of_category_set(get_category_set(args.categories))
        except CategorySetError as exc:
            raise UsageError(f"error: --categories: {exc}") from None
    else:
        protocol = get_protocol(args.protocol or "nocs")
    try:
        if args.json_out is not None:
            _check_json_out(Path(args.json_out), args.overwrite)
        results, sources = load_results(args.results, skip_bad=args.skip_bad, progress=progress_enabled(args))
        evaluation = evaluate_protocol(results, protocol, iou=args.iou, sources=sources)
    except ResultFormatError as exc:
        raise UsageError(f"error: {exc}") from None

    if not args.quiet:
        iou_label = ("original (NOCS reference)" if evaluation["iou"] == "original"
                     else "corrected (axis-aligned, CATRE)")
        protocol_label = "" if protocol.name == "nocs" else f"protocol {protocol.name} ({protocol.title}); "
        print(
            f"{protocol_label}{evaluation['num_images']} images evaluated ({evaluation['num_empty_images']} "
            f"without GT or predictions skipped), {evaluation['num_gt_instances']} GT instances, "
            f"{evaluation['num_pred_instances']} predictions; 3D IoU: {iou_label}; AP in %\n"
        )
    print(format_table(evaluation))
    tied = evaluation["tied_score_classes"]
    if tied and not args.quiet:
        # e.g. ground-truth masks (every score 1): the AP then rewards an arbitrary order
        print(f"\nevery prediction of {', '.join(tied)} has the same score, so their pose APs depend on the "
              "order in which the sort leaves ties; the recall (% of the pose-evaluated GT objects within "
              "each threshold) does not:\n")
        print(format_table(evaluation, "recall_table"))
    if args.json_out is not None:
        out = Path(args.json_out)
        head = None if protocol.name == "nocs" else {"protocol": protocol.name,
                                                      "category_set": protocol.category_set.label}
        try:
            data = {**table_to_json(evaluation["table"], head),
                    "pose_recall": table_to_json(evaluation["recall_table"]),
                    "tied_score_classes": evaluation["tied_score_classes"]}
            text = json.dumps(data, indent=2, allow_nan=False) + "\n"
            atomic_write_bytes(out, text.encode())
        except OSError as exc:
            raise UsageError(f"error: cannot write {out}: {exc}") from None
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_cli(PROG, lambda: _main(argv))


if __name__ == "__main__":
    raise SystemExit(main())
