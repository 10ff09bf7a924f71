"""benchmarks/params.py and benchmarks/fps.py run end to end and report consistent numbers.

Speeds are not asserted (this is a noisy 2-core machine; targets are read off the printed
numbers), only that every number the README quotes is there, finite and consistent.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str, *args: str) -> str:
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / name), *args], capture_output=True,
                          text=True, timeout=600, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_params_attributes_every_parameter_once_and_the_frozen_backbone_to_the_encoder(tmp_path):
    out = tmp_path / "params.json"
    text = _script("params.py", "--preset", "tiny", "--preset", "vits14", "--no-onnx", "--json", str(out))
    assert "The paper's Table" in text
    reports = {rep["preset"]: rep for rep in json.loads(out.read_text())["presets"]}
    for rep in reports.values():
        graphs = rep["graphs"]
        for kind in ("trainable", "frozen", "total"):
            assert sum(g[kind] for g in graphs.values()) == rep["total"][kind], (rep["preset"], kind)
        assert graphs["encoder"]["total"] > 0 and graphs["pose_head"]["total"] > 0
    vits = reports["vits14"]["graphs"]
    # DINOv2 ViT-S/14 runs frozen inside encoder.onnx: 21.5 M of its 22.06 M weights (not the 37x37
    # position table, the final norm or the mask token).
    assert 21.4e6 < vits["encoder"]["frozen"] < 21.6e6
    assert reports["tiny"]["memory_bank"]["entries"] == 6 * 96


def test_fps_benchmark_writes_every_reported_key(tmp_path):
    out = tmp_path / "fps.json"
    text = _script("fps.py", "--preset", "tiny", "--objects", "2", "--frames", "2", "--int8",
                   "--accuracy-objects", "4", "--json", str(out))
    result = json.loads(out.read_text())
    for key in ("torch_ms_per_object", "onnx_fp32_ms_per_object", "onnx_int8_ms_per_object", "ms_per_frame",
                "encoder_gflop_per_object", "encoder_gflops_achieved", "gemm_gflops_ceiling", "first_pose_s",
                "encoder_fraction_of_ceiling", "memory_share_update"):
        assert isinstance(result[key], float) and math.isfinite(result[key]) and result[key] > 0, key
    assert result["openvino_fp32_ms_per_object"] is None  # not asked for
    assert set(result["stages_ms"]) == {"preprocess", "sampling", "encoder", "memory_update", "memory_read",
                                        "pose_head", "postprocess"}
    assert result["settings"]["objects_per_batch"] == 2 and result["settings"]["threads"] == 2
    assert 0.7 < result["encoder_gflop_per_object"] < 0.9  # the tiny preset's counted FLOPs
    assert result["accuracy_vs_fp32"]["onnx_int8"]["objects"] == 4
    assert "| onnxruntime int8 |" in text and "process start to first pose" in text
    for contender in ("onnx_fp32", "onnx_int8"):  # the encoder's per-branch profile
        branches = result["encoder_branches"][contender]
        assert set(branches["share"]) == {"image", "point", "keypoints", "aggregation", "other"}
        assert math.isclose(sum(branches["share"].values()), 1.0, rel_tol=1e-9)
        assert all(math.isfinite(ms) and ms >= 0 for ms in branches["ms_per_run"].values())
        assert branches["ms_per_run"]["point"] > 0 and branches["ms_per_run"]["image"] > 0
    stages = result["per_frame_stages"]
    assert stages["identical"] is True and stages["frames"] >= 2
    assert all(math.isfinite(ms) and ms > 0 for ms in stages["ms"].values())
    # whole frames with the int8 graphs too, and the share of the work outside the graphs
    assert result["ms_per_frame_int8"] > 0 and set(result["stages_ms_int8"]) == set(result["stages_ms"])
    for share in result["outside_graphs_share"].values():
        assert 0 < share < 1
    outside = sum(result["stages_ms"][s] for s in result["outside_graphs_stages"])
    assert outside < result["ms_per_frame"]

    # benchmarks/targets.py over two runs (here the same file twice: its spread is zero)
    table = _script("targets.py", str(out), str(out))
    assert "2 fps.py runs" in table and "| onnxruntime int8 |" in table
    speedup = result["onnx_int8_speedup_vs_torch"]
    verdict = "yes (2 of 2 runs)" if speedup >= 4.0 else "no (0 of 2 runs)"
    assert f"| int8 pipeline vs torch eager fp32 | at least 4.00x | {speedup:.2f}x, {speedup:.2f}x | {verdict} |" in table
    share = result["outside_graphs_share"]["onnx_int8"]
    assert f"{100 * share:.1f} %, {100 * share:.1f} %" in table
    assert "| process start to first pose | at most 1.50s |" in table

    # fps.py never replaces an existing --json unasked; it refuses before any work
    before = out.read_bytes()
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "fps.py"), "--json", str(out)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 2 and "exists; pass --overwrite" in done.stderr and out.read_bytes() == before


def test_targets_refuses_what_is_not_an_fps_result(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "targets.py"), str(bad),
                           str(tmp_path / "missing.json")], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "not an fps.py JSON result" in done.stderr
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "targets.py")], capture_output=True, text=True,
                          timeout=60, cwd=ROOT)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and done.stderr.startswith("targets.py: ")


def test_encoder_branch_of_a_node_fused_by_onnxruntime_is_its_scope(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import fps

    assert fps.branch_of("/aggregation/blocks.0/Gemm") == "aggregation"
    assert fps.branch_of("fused /aggregation/blocks.0/Gemm") == "aggregation"  # Gemm + Relu fused at load
    assert fps.branch_of("fused /point_branch/sa_layers.0/MatMul") == "point"
    assert fps.branch_of("ReorderOutput") == fps.OTHER_BRANCH


def test_run_targets_refuses_an_existing_output_folder_before_any_work(tmp_path):
    earlier = tmp_path / "earlier"
    earlier.mkdir()
    (earlier / "vits14_run1.json").write_text("{}")
    done = subprocess.run(["bash", str(ROOT / "benchmarks" / "run_targets.sh"), str(earlier)], capture_output=True,
                          text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1 and "exists" in done.stderr
    assert [p.name for p in earlier.iterdir()] == ["vits14_run1.json"]
    assert (earlier / "vits14_run1.json").read_text() == "{}"


def test_int8_scopes_measures_every_variant_with_the_exports_own_check(tmp_path):
    out = tmp_path / "scopes.json"
    text = _script("int8_scopes.py", "--preset", "tiny", "--objects", "2", "--accuracy-objects", "4", "--runs", "2",
                   "--json", str(out))
    variants = json.loads(out.read_text())["variants"]
    assert list(variants) == ["shipped", "point_int8", "keypoints_int8", "aggregation_int8", "all_int8", "fp32"]
    assert variants["shipped"]["fp32_scopes"] == ["/point_branch/", "/keypoint_detector/", "/aggregation/"]
    assert variants["point_int8"]["fp32_scopes"] == ["/keypoint_detector/", "/aggregation/"]
    assert variants["all_int8"]["fp32_scopes"] == []
    for name, result in variants.items():
        assert math.isfinite(result["encoder_ms"]["median"]) and result["encoder_ms"]["median"] > 0, name
        assert 0 < result["point_side_share"] < 1, name
        assert set(result["branch_kernel_ms"]) == {"image", "point", "keypoints", "aggregation", "other"}
        if name != "fp32":
            accuracy = result["accuracy"]
            assert accuracy["objects"] == 4 and 0 <= accuracy["fraction_within"] <= 1, name
            assert math.isfinite(accuracy["rotation_deg"]["max"]), name
            assert f"| {name} | {100 * accuracy['fraction_within']:.1f} % |" in text
    # the point branch quantized really is another graph: its poses move, the shipped variant's do not
    # (the random tiny model's int8 graph touches only the memory-entry MLP, unused by frozen poses)
    assert variants["shipped"]["accuracy"]["rotation_deg"]["max"] == 0.0
    assert variants["all_int8"]["accuracy"]["rotation_deg"]["max"] > 0.0

    before = out.read_bytes()
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "int8_scopes.py"), "--json", str(out)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "exists; pass --overwrite" in done.stderr
    assert out.read_bytes() == before
