"""Issue 13's speed targets over repeated ``benchmarks/fps.py`` runs: the table with its spread, and
which targets hold in how many runs.

    python benchmarks/fps.py --preset vits14 --objects 4 --int8 --json run1.json   # repeat N times
    python benchmarks/targets.py run1.json run2.json ...

Every ratio is taken inside one run (the contenders alternate batch by batch there), then summarised
over the runs as median and min-max: the host's noise moves whole runs (25 % between two runs of the
same benchmark were seen), not the ratios inside one. A target "holds" when it holds in every run;
the count of runs it holds in is printed beside it. Reads only JSON files (capped in size).
"""
from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mempose.cli_common import OneLineParser, UsageError, run_cli

MAX_RESULT_BYTES = 16 << 20  # an fps.py result is ~20 KB
FAST_PATHS = ("onnx_int8", "openvino_fp32", "openvino_bf16")
FP32_PATHS = ("onnx_fp32", "openvino_fp32")
CONTENDER_LABELS = {"torch": "torch eager fp32", "onnx_fp32": "onnxruntime fp32", "onnx_int8": "onnxruntime int8",
                    "openvino_fp32": "OpenVINO fp32", "openvino_bf16": "OpenVINO bf16 backbone"}
GRAPH_BRANCHES_NOT_IMAGE = ("point", "keypoints", "aggregation")


@dataclass(frozen=True)
class Target:
    """One of issue 13's targets: ``value(run)`` (None when the run did not measure it) against a bound."""

    name: str
    value: Callable[[dict[str, Any]], float | None]
    bound: float
    at_least: bool  # True: value >= bound holds; False: value <= bound holds
    unit: str = ""

    def holds(self, value: float) -> bool:
        return value >= self.bound if self.at_least else value <= self.bound


def _speedup(run: dict[str, Any], name: str) -> float | None:
    return run.get(f"{name}_speedup_vs_torch")


def _best_fp32(run: dict[str, Any]) -> float | None:
    values = [v for v in (_speedup(run, name) for name in FP32_PATHS) if v is not None]
    return max(values) if values else None


def _non_image_share(run: dict[str, Any]) -> float | None:
    branches = (run.get("encoder_branches") or {}).get("onnx_int8")
    return sum(branches["share"][b] for b in GRAPH_BRANCHES_NOT_IMAGE) if branches else None


def _outside_share(run: dict[str, Any]) -> float | None:
    return (run.get("outside_graphs_share") or {}).get("onnx_int8")


def _worst_accuracy(run: dict[str, Any]) -> float | None:
    records = [acc["fraction_within"] for name, acc in (run.get("accuracy_vs_fp32") or {}).items()
               if name in FAST_PATHS]
    return min(records) if records else None


TARGETS: tuple[Target, ...] = (
    Target("int8 pipeline vs torch eager fp32", lambda r: _speedup(r, "onnx_int8"), 4.0, True, "x"),
    Target("int8 moonshot vs torch eager fp32", lambda r: _speedup(r, "onnx_int8"), 6.0, True, "x"),
    Target("best fp32 path vs torch eager fp32", _best_fp32, 2.0, True, "x"),
    Target("point + keypoints + aggregation share of the int8 encoder", _non_image_share, 0.40, False, "share"),
    Target("work outside the graphs, share of an int8 frame", _outside_share, 0.15, False, "share"),
    Target("fast paths within 1 deg / 0.5 cm of fp32 (worst path)", _worst_accuracy, 0.95, True, "share"),
    Target("process start to first pose", lambda r: r.get("first_pose_s"), 1.5, False, "s"),
)


def read_run(path: Path) -> dict[str, Any]:
    """One fps.py result; a missing, huge or non-JSON file is a usage error naming it."""
    try:
        size = path.stat().st_size
        if size > MAX_RESULT_BYTES:
            raise UsageError(f"{path}: {size} bytes is not an fps.py result (at most {MAX_RESULT_BYTES})")
        run = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UsageError(f"{path}: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UsageError(f"{path}: not an fps.py JSON result ({exc})") from None
    if not isinstance(run, dict) or not isinstance(run.get("torch_ms_per_object"), (int, float)):
        raise UsageError(f"{path}: not an fps.py JSON result (no torch_ms_per_object)")
    return run


def summary(values: list[float]) -> str:
    """median (min-max) of finite values; '-' when none."""
    finite = [v for v in values if v is not None and math.isfinite(v)]
    if not finite:
        return "-"
    med = float(np.median(finite))
    return f"{med:.2f} ({min(finite):.2f}-{max(finite):.2f})" if len(finite) > 1 else f"{med:.2f}"


def format_value(target: Target, value: float) -> str:
    return f"{100 * value:.1f} %" if target.unit == "share" else f"{value:.2f}{target.unit}"


def report(runs: list[dict[str, Any]]) -> list[str]:
    first = runs[0]
    settings = first.get("settings", {})
    lines = [f"### {first.get('preset')}: {len(runs)} fps.py runs, K = {settings.get('objects_per_batch')} objects "
             f"per batch, {settings.get('threads')} threads, machine {settings.get('machine')}",
             "", "| contender | ms / object, median of runs (min-max) | vs torch eager, median (min-max) |",
             "|---|---:|---:|"]
    for name, label in CONTENDER_LABELS.items():
        ms = [r.get(f"{name}_ms_per_object") for r in runs]
        if all(v is None for v in ms):
            continue
        ratio = "1.00x" if name == "torch" else summary([_speedup(r, name) for r in runs]) + "x"
        lines.append(f"| {label} | {summary(ms)} | {ratio} |")
    lines += ["", "| target | bound | per run | holds |", "|---|---:|---|---|"]
    for target in TARGETS:
        values = [target.value(r) for r in runs]
        measured = [v for v in values if v is not None and math.isfinite(v)]
        bound = ("at least " if target.at_least else "at most ") + format_value(target, target.bound)
        per_run = ", ".join("-" if v is None or not math.isfinite(v) else format_value(target, v) for v in values)
        if not measured:
            verdict = "not measured"
        else:
            held = sum(target.holds(v) for v in measured)
            verdict = (("yes" if held == len(runs) else "no") + f" ({held} of {len(runs)} runs)")
        lines.append(f"| {target.name} | {bound} | {per_run} | {verdict} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    return run_cli("targets.py", lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    parser = OneLineParser(prog="targets.py", description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="fps.py --json files of repeated runs (same preset and settings)")
    args = parser.parse_args(argv)
    runs = [read_run(Path(p)) for p in args.runs]
    presets = {(r.get("preset"), json.dumps(r.get("settings", {}).get("objects_per_batch"))) for r in runs}
    if len(presets) > 1:
        raise UsageError(f"the runs mix presets or batch sizes {sorted(presets)}; compare like with like")
    print("\n".join(report(runs)))
    return 0

if __name__ == "__main__":
    sys.exit(main())
