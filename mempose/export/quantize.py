"""Dynamic int8 variants of an exported model directory, checked against its fp32 graphs.

``quantize_model_dir(DIR)`` writes ``<graph>.int8.onnx`` next to the fp32 graphs with onnxruntime's
``quantize_dynamic``: int8 weights (``QInt8``, signed, one scale per output channel, symmetric), uint8
activations quantized at run time per tensor (``DynamicQuantizeLinear``), and ``MatMulConstBOnly``
so that activation x activation matmuls (attention scores, kNN distances) stay fp32. It quantizes
the plain exported graphs: ``quantize_dynamic`` cannot handle graphs already rewritten by
``onnxruntime.transformers``' optimizer, and onnxruntime applies its own fusions (it turns
``DynamicQuantizeLinear + MatMulInteger + Mul`` into ``DynamicQuantizeMatMul``) when it loads them.

Then the check (:mod:`mempose.eval.parity`): the fp32 and the int8 :class:`PoseSession` (frozen
memory) pose the same rendered test objects (for a model of any category set: classes the renderer
lacks are posed by stand-in objects, as mempose.eval.parity says); the int8 graphs pass when at least
95 % of the objects are within 1 degree AND 0.5 cm of fp32; otherwise they are removed again (the fp32 directory stays
as it was) unless ``force``. The manifest lists them under the optional top-level
key ``"int8"`` (graph files, options, accuracy) and hashes them in ``"files"``.

Decisions (their measurements: docs/performance.md, "Measurements behind the defaults"):

* Only the encoder is quantized (``QUANTIZED_GRAPHS``): it holds most of the weights; memory_read and
  pose_head are a small share of the frame and int8 makes them no faster.
* In the encoder only MatMuls are quantized (``ENCODER_OP_TYPES``): ``ConvInteger`` has no packed
  kernel (im2col + integer GEMM), so int8 Convs are slower than onnxruntime's NCHWc fp32 ``Conv`` and
  less accurate (a ``Gemm``, such as GAFA's neighbour layers, is quantized as a MatMul).
* The MatMuls of the point branch, the keypoint detector and the aggregation (GAFA) stay fp32
  (``FP32_SCOPES``), so int8 covers the image branch's (DINOv2's) and the few outside the branches.
  The point branch carries coordinates and local geometry, and quantized it moved the shipped model's
  poses about five times farther from fp32 than the rest of the encoder did. A better trained model was more sensitive: tiny_next at iteration
  2000 passed the check only with the keypoint detector and the aggregation in fp32 too
  (docs/shipped_model.md). Keeping those two fp32 costs almost no speed: on the AMX Xeon their
  branches ran 46.7 / 68.3 ms per 4-object vits14 batch in fp32 and 46.4 / 66.0 ms in int8
  (their time is attention products and memory-bound work, which int8 does not touch), against
  210 / 92 ms for the DINOv2 blocks. Measured again with ``benchmarks/int8_scopes.py`` on the
  10000-iteration tiny.pt: with the point branch, the detector or GAFA in int8 only 81 / 89 / 81 %
  of the objects are within the tolerances (all three: 72 %), for a vits14 encoder at most 11 %
  faster (docs/performance.md).
* int8 is faster only on CPUs with VNNI (``vpdpbusd``) or AMX; without them MLAS's u8s8 GEMM is no
  faster than its fp32 GEMM and dynamic quantization adds passes over every activation, so int8
  then buys smaller weight files only.
* ``REDUCE_RANGE = True``: without VNNI, ``vpmaddubsw`` adds two u8 x s8 products into a saturating
  int16, which overflows when both operands are near full range; 7-bit weights (+-64) cannot
  saturate (255 * 64 * 2 < 32767). The saturation is real (the shipped tiny model failed the check
  without it, when its keypoint detector and GAFA were still quantized), and on VNNI CPUs 7-bit weights cost little.
* Not used: onnxruntime's ``quant_pre_process``. Its symbolic shape inference fails on the encoder
  (an assertion in ``_infer_Reshape`` on the data-dependent reshapes); without it, it only turns
  ``Constant`` nodes into initializers, which changes nothing the quantizer does.
"""
from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mempose.errors import MemPoseError
from mempose.eval.parity import (
    DEFAULT_TEST_OBJECTS,
    MIN_PASS_FRACTION,
    ROTATION_TOLERANCE_DEG,
    TEST_SET_SEED,
    TRANSLATION_TOLERANCE_CM,
    accuracy_table,
    compare_sessions,
)
from mempose.runtime.manifest import MANIFEST_NAME, load_manifest, write_manifest

QUANTIZED_GRAPHS: tuple[str, ...] = ("encoder",)
ENCODER_OP_TYPES: tuple[str, ...] = ("MatMul",)
REDUCE_RANGE = True
INT8_SUFFIX = ".int8.onnx"
# Name scopes (exported node-name prefixes) whose MatMuls and Gemms stay fp32; see the module docstring.
FP32_SCOPES: tuple[str, ...] = ("/point_branch/", "/keypoint_detector/", "/aggregation/")

# How the export's own steps open the directory they are still writing (load_manifest / PoseSession)
EXPORT_CHECK = {"allow_staging": True, "allow_unverified": True}


class QuantizeError(RuntimeError, MemPoseError):
    """A quantized graph is not a valid stand-in for its fp32 graph."""


class NothingToQuantize(QuantizeError):
    """The graph has no layer the int8 rules apply to (e.g. the tiny preset without memory: its image
    branch is convolutions, and every MatMul is in an fp32 scope)."""


@dataclass
class Int8Report:
    """What :func:`quantize_model_dir` did. ``kept``: the int8 graphs are in the directory."""

    passed: bool
    kept: bool
    files: list[str]
    accuracy: dict[str, Any] | None  # None: no check ran (``nothing``)
    options: dict[str, Any] = field(default_factory=dict)
    nothing: str | None = None  # why no graph was quantized (NothingToQuantize), when none was


def int8_file_name(fp32_file: str) -> str:
    """``encoder.onnx`` -> ``encoder.int8.onnx``."""
    stem = fp32_file[: -len(".onnx")] if fp32_file.endswith(".onnx") else fp32_file
    return stem + INT8_SUFFIX


def quantization_options(reduce_range: bool = REDUCE_RANGE,
                         fp32_scopes: Sequence[str] = FP32_SCOPES) -> dict[str, Any]:
    """The settings recorded in the manifest (``manifest["int8"]["options"]``)."""
    import onnxruntime

    return {
        "method": "onnxruntime.quantization.quantize_dynamic",
        "weight_type": "QInt8",
        "activation_type": "QUInt8 (dynamic, per tensor)",
        "per_channel": True,
        "reduce_range": bool(reduce_range),
        "op_types": {name: list(ENCODER_OP_TYPES) for name in QUANTIZED_GRAPHS},
        "extra_options": {"MatMulConstBOnly": True},
        "fp32_scopes": list(fp32_scopes),
        "onnxruntime": onnxruntime.__version__,
    }


def vector_weight_matmuls(path: Path) -> list[str]:
    """MatMul nodes of the graph whose constant B is not a 2-D matrix (a 1-D weight vector).

    onnxruntime fuses a quantized MatMul with the Add after it into ``MatMulIntegerToFloat`` and
    takes the Add's operand as a per-column bias; with a 1-D B (a mat-vec, whose output has no
    column axis) that fusion is wrong and the session fails at run time ("bias tensor's element
    count must equal B's last dimension"). Such mat-vecs are tiny, so they stay fp32.
    """
    import onnx

    graph = onnx.load(str(path), load_external_data=False).graph
    ranks = {t.name: len(t.dims) for t in graph.initializer}
    return [node.name for node in graph.node
            if node.op_type == "MatMul" and node.input[1] in ranks and ranks[node.input[1]] != 2]


def scoped_matmuls(path: Path, scopes: Sequence[str] = FP32_SCOPES) -> list[str]:
    """The names to exclude for the MatMul and Gemm nodes whose names start with one of ``scopes``.

    The dynamic quantizer first replaces every Gemm ``G`` by a MatMul named ``G_MatMul`` (and an Add),
    then quantizes by those names, so a Gemm is excluded by both names.
    """
    import onnx

    graph = onnx.load(str(path), load_external_data=False).graph
    names = []
    for node in graph.node:
        if node.name.startswith(tuple(scopes)) and node.op_type in ("MatMul", "Gemm"):
            names.append(node.name)
            if node.op_type == "Gemm":
                names.append(node.name + "_MatMul")
    return names


def quantizable_matmuls(path: Path, excluded: Sequence[str]) -> list[str]:
    """The MatMul and Gemm nodes that dynamic quantization turns into integer ones: a constant weight (an
    initializer: ``MatMulConstBOnly``) and not in ``excluded``."""
    import onnx

    graph = onnx.load(str(path), load_external_data=False).graph
    weights = {t.name for t in graph.initializer}
    skip = set(excluded)
    return [node.name for node in graph.node if node.op_type in ("MatMul", "Gemm") and len(node.input) > 1
            and node.input[1] in weights and node.name not in skip]


def quantize_graph(source: Path, target: Path, op_types: tuple[str, ...], reduce_range: bool,
                   fp32_scopes: Sequence[str] = FP32_SCOPES) -> list[str]:
    """Write the dynamic int8 version of the fp32 graph ``source`` to ``target`` and check it.

    Returns the names of the nodes of ``op_types`` left in fp32 (:func:`vector_weight_matmuls`,
    :func:`scoped_matmuls` of ``fp32_scopes``).
    """
    from onnxruntime.quantization import QuantType, quantize_dynamic

    excluded = sorted(set(vector_weight_matmuls(source)) | set(scoped_matmuls(source, fp32_scopes)))
    if not quantizable_matmuls(source, excluded):
        raise NothingToQuantize(f"{source.name} has no MatMul with a constant weight outside the fp32 scopes "
                                f"({', '.join(fp32_scopes) or 'none'}), so int8 has nothing to quantize")
    quant_logger = logging.getLogger()  # the quantizer warns about pre-processing through the root logger
    level = quant_logger.level
    quant_logger.setLevel(logging.ERROR)
    try:
        quantize_dynamic(str(source), str(target), op_types_to_quantize=list(op_types), per_channel=True,
                         reduce_range=reduce_range, weight_type=QuantType.QInt8, nodes_to_exclude=excluded,
                         extra_options={"MatMulConstBOnly": True})
    finally:
        quant_logger.setLevel(level)
    check_int8_graph(source, target)
    return excluded


def check_int8_graph(fp32_path: Path, int8_path: Path) -> dict[str, int]:
    """Raise :class:`QuantizeError` unless ``int8_path`` has the fp32 graph's input/output names, at
    least one integer op, and only signed int8 weights; returns the count of each integer op."""
    import onnx

    fp32, int8 = onnx.load(str(fp32_path)), onnx.load(str(int8_path))
    for kind in ("input", "output"):
        want = [v.name for v in getattr(fp32.graph, kind)]
        got = [v.name for v in getattr(int8.graph, kind)]
        if got != want:
            raise QuantizeError(f"{int8_path}: graph {kind}s {got} differ from {fp32_path.name}'s {want}")
    initializers = {t.name: t for t in int8.graph.initializer}
    unsigned = sorted(name for name, t in initializers.items() if t.data_type == onnx.TensorProto.UINT8)
    if unsigned:
        raise QuantizeError(f"{int8_path}: uint8 weights {unsigned[:3]} (weights must be signed QInt8)")
    counts: dict[str, int] = {}
    for node in int8.graph.node:
        if node.op_type in ("MatMulInteger", "ConvInteger"):
            counts[node.op_type] = counts.get(node.op_type, 0) + 1
            weight = initializers.get(node.input[1])
            if weight is None or weight.data_type != onnx.TensorProto.INT8:
                raise QuantizeError(f"{int8_path}: {node.name} has no int8 weight initializer")
    if not counts:
        raise QuantizeError(f"{int8_path}: no node was quantized (no MatMulInteger / ConvInteger)")
    return counts


def compare_precisions(model_dir: str | os.PathLike, objects: int = DEFAULT_TEST_OBJECTS,
                       rotation_tol_deg: float = ROTATION_TOLERANCE_DEG,
                       translation_tol_cm: float = TRANSLATION_TOLERANCE_CM,
                       min_fraction: float = MIN_PASS_FRACTION, seed: int = TEST_SET_SEED,
                       threads: int | None = None) -> dict[str, Any]:
    """:func:`compare_sessions` of the fp32 and the int8 sessions of ``model_dir`` (listing int8 graphs).

    Part of the export (``model_dir`` may still be staging, its fp32 graphs exported ``--no-verify``):
    the int8 graphs are compared with the fp32 ones, whatever the fp32 check against torch said.
    """
    from mempose.runtime.session import PoseSession

    return compare_sessions(PoseSession(model_dir, precision="fp32", threads=threads, **EXPORT_CHECK),
                            PoseSession(model_dir, precision="int8", threads=threads, **EXPORT_CHECK),
                            objects, rotation_tol_deg, translation_tol_cm, min_fraction, seed)


def quantize_model_dir(model_dir: str | os.PathLike, objects: int = DEFAULT_TEST_OBJECTS, force: bool = False,
                       reduce_range: bool = REDUCE_RANGE, rotation_tol_deg: float = ROTATION_TOLERANCE_DEG,
                       translation_tol_cm: float = TRANSLATION_TOLERANCE_CM,
                       min_fraction: float = MIN_PASS_FRACTION, threads: int | None = None,
                       log: Callable[[str], None] = print,
                       fp32_scopes: Sequence[str] = FP32_SCOPES) -> Int8Report:
    """Add int8 graphs to the fp32 model directory ``model_dir`` and check them (see module doc).

    ``fp32_scopes``: the name scopes whose MatMuls stay fp32 (default :data:`FP32_SCOPES`; other values
    are for measuring the choice, ``benchmarks/int8_scopes.py``), recorded in the manifest's options.

    The manifest gains ``"int8": {"graphs", "options", "accuracy", "passed"}`` and the int8 files
    in ``"files"``. When the check fails and not ``force``, the int8 files are deleted and the
    manifest is restored (the report says ``kept=False``); nothing is raised, the caller decides.
    """
    model_dir = Path(model_dir)
    manifest = load_manifest(model_dir, **EXPORT_CHECK)
    earlier = set((manifest.int8 or {}).get("graphs", {}).values())  # re-quantizing replaces them
    original = {key: value for key, value in manifest.data.items() if key != "int8"}
    original["files"] = [name for name in manifest.data["files"] if name not in earlier]
    graphs: dict[str, str] = {}
    kept_fp32: dict[str, list[str]] = {}
    try:
        for name in QUANTIZED_GRAPHS:
            fp32_file = manifest.graph(name).file
            graphs[name] = int8_file_name(fp32_file)
            kept_fp32[name] = quantize_graph(model_dir / fp32_file, model_dir / graphs[name], ENCODER_OP_TYPES,
                                             reduce_range, fp32_scopes)
        options = {**quantization_options(reduce_range, fp32_scopes), "excluded_nodes": kept_fp32}
        data = {**original, "files": [*original["files"], *graphs.values()],
                "int8": {"graphs": graphs, "options": options, "accuracy": None, "passed": None}}
        write_manifest(model_dir, data)
        accuracy = compare_precisions(model_dir, objects, rotation_tol_deg, translation_tol_cm, min_fraction,
                                      threads=threads)
    except NothingToQuantize as exc:  # the fp32 directory is the model; the caller says int8 was not made
        _remove_int8(model_dir, graphs.values(), original)
        log(f"int8: {exc}")
        return Int8Report(False, False, [], None, nothing=str(exc))
    except BaseException:
        _remove_int8(model_dir, graphs.values(), original)
        raise
    for line in accuracy_table(accuracy):
        log(line)
    passed = accuracy["passed"]
    if not passed and not force:
        _remove_int8(model_dir, graphs.values(), original)
        return Int8Report(False, False, [], accuracy, options)
    data["int8"].update(accuracy=accuracy, passed=passed)
    write_manifest(model_dir, data)
    for stale in earlier - set(graphs.values()):  # int8 files of an earlier run no longer listed
        (model_dir / stale).unlink(missing_ok=True)
    return Int8Report(passed, True, list(graphs.values()), accuracy, options)


def _remove_int8(model_dir: Path, files, original: dict[str, Any]) -> None:
    for name in files:
        (model_dir / name).unlink(missing_ok=True)
    if (model_dir / MANIFEST_NAME).exists():
        write_manifest(model_dir, original)


def refusal_message(model_dir: Path, accuracy: dict[str, Any]) -> str:
    crit = accuracy["criterion"]
    return (f"int8 accuracy check failed: only {accuracy['fraction_within']:.1%} of {accuracy['objects']} objects "
            f"within {crit['rotation_deg']:g} deg and {crit['translation_cm']:g} cm of fp32 (need "
            f"{crit['min_fraction']:.0%}); the int8 graphs were not kept, the fp32 model directory {model_dir} is "
            f"valid (pass --int8-force to keep them anyway)")

