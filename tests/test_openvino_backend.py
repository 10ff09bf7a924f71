"""The optional OpenVINO backend gives the onnxruntime poses on a real exported tiny model directory.

Tests that run OpenVINO skip when it is not installed (it is the ``mempose[openvino]`` extra, not in
CI); the backend-name check and the missing-package message run everywhere.
"""
from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from mempose.data.synth import main as synth_main
from mempose.export.exporter import export_model, random_valid_inputs
from mempose.geometry.fps import fps_index_chain
from mempose.model.network import MemPose
from mempose.runtime.cli import main as run_main
from mempose.runtime.session import PoseSession

SHIPPED_TINY = Path(__file__).resolve().parents[1] / "models" / "tiny.pt"
POSE_FIELDS = ("rotation", "translation", "size", "kpt_nocs", "keypoints")


@pytest.fixture(scope="module")
def tiny_dir(tiny_checkpoint, tiny_model_dir):
    """The shared tiny model (its bank full for every category, so memory_read runs) and its directory."""
    return MemPose.from_checkpoint(tiny_checkpoint), tiny_model_dir


@pytest.fixture(scope="module")
def both_sessions(tiny_dir):
    pytest.importorskip("openvino")
    model, model_dir = tiny_dir
    return model, PoseSession(model_dir), PoseSession(model_dir, threads=2, backend="openvino")


@pytest.mark.parametrize("batch", [1, 3])
def test_openvino_poses_match_onnxruntime(both_sessions, batch):
    model, ort_session, ov_session = both_sessions
    inputs = random_valid_inputs(model, batch, np.random.default_rng(batch))
    category = inputs["category"]
    assert ov_session.bank.warm()[category].all()  # the read is part of what is compared
    fps = fps_index_chain(inputs["points"], ov_session.fps_npoints)
    args = (inputs["rgb"], inputs["points"], inputs["choose_idx"], category)
    want = ort_session.predict(*args, fps_idx=fps)
    got = ov_session.predict(*args, fps_idx=fps)
    for name in POSE_FIELDS:
        assert getattr(got, name).shape == getattr(want, name).shape, name
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), atol=1e-4, rtol=0, err_msg=name)


def test_openvino_graph_names_order_and_selected_outputs(both_sessions):
    model, ort_session, ov_session = both_sessions
    for name, graph in ov_session.sessions.items():
        ort_graph = ort_session.sessions[name]
        assert [p.name for p in graph.get_inputs()] == [p.name for p in ort_graph.get_inputs()], name
        assert [p.name for p in graph.get_outputs()] == [p.name for p in ort_graph.get_outputs()], name
    graph = ov_session.sessions["memory_read"]
    rng = np.random.default_rng(0)
    feeds = {n: rng.normal(size=(2, 96, 64)).astype(np.float32) for n in ("global_feats", "memory_rows")}
    (everything,) = graph.run(None, feeds)
    (selected,) = graph.run(["aug_feats"], feeds)
    assert everything.shape == (2, 96, 64)
    np.testing.assert_array_equal(everything, selected)  # and the first result survived the second run
    with pytest.raises(ValueError, match="no outputs named"):
        graph.run(["nope"], feeds)
    with pytest.raises(ValueError, match="memory_read.onnx: feeds"):
        graph.run(None, {"global_feats": feeds["global_feats"]})


def test_unknown_backend_is_refused(tiny_dir):
    with pytest.raises(ValueError, match="backend must be one of"):
        PoseSession(tiny_dir[1], backend="nope")


def test_missing_openvino_says_how_to_install(tiny_dir, monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # makes `import openvino` fail, as when absent
    with pytest.raises(ImportError, match="pip install openvino"):
        PoseSession(tiny_dir[1], backend="openvino")


def test_mempose_run_backend_openvino_matches_onnxruntime(tiny_dir, tmp_path):
    pytest.importorskip("openvino")
    frames = tmp_path / "frames"
    assert synth_main(["--out", str(frames), "--frames", "2", "--seed", "3", "--split", "test",
                       "--frames-per-scene", "2", "--no-progress"]) == 0
    objects = {}
    for backend in ("onnxruntime", "openvino"):
        out = tmp_path / backend
        assert run_main(["--images", str(frames), "--model", str(tiny_dir[1]), "--out", str(out),
                         "--backend", backend, "--no-progress"]) == 0
        records = [json.loads(line) for line in (out / "poses.jsonl").read_text().splitlines()]
        assert len(records) == 2 and all(r["status"] == "ok" for r in records)
        objects[backend] = [o for r in records for o in r["objects"]]
    assert len(objects["openvino"]) == len(objects["onnxruntime"]) > 0
    for got, want in zip(objects["openvino"], objects["onnxruntime"]):
        for key in ("R", "t", "size"):
            np.testing.assert_allclose(got[key], want[key], atol=1e-4, rtol=0, err_msg=key)


def _run_on_real_frames(model_dir, frames, tmp_path, *options: str) -> int:
    """mempose-run on real rendered frames (so that the options are what fails) -> exit status."""
    return run_main(["--images", str(frames), "--model", str(model_dir), "--out", str(tmp_path / "out"),
                     *options, "--no-progress"])


def test_mempose_run_without_openvino_exits_2(tiny_dir, rendered_frames, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "openvino", None)
    assert _run_on_real_frames(tiny_dir[1], rendered_frames, tmp_path, "--backend", "openvino") == 2
    assert "pip install openvino" in capsys.readouterr().err


def test_bf16_needs_the_openvino_backend(tiny_dir, rendered_frames, tmp_path, capsys):
    with pytest.raises(ValueError, match="bf16.*needs backend 'openvino'"):
        PoseSession(tiny_dir[1], precision="bf16")
    assert _run_on_real_frames(tiny_dir[1], rendered_frames, tmp_path, "--precision", "bf16") == 2
    assert "precision 'bf16' needs backend 'openvino'" in capsys.readouterr().err
    assert not (tmp_path / "out" / "poses.jsonl").exists()


def test_split_graph_runs_like_the_whole_graph_and_refuses_a_missing_node(tiny_dir):
    pytest.importorskip("openvino")
    from mempose.runtime.openvino_backend import open_openvino_graph, open_openvino_split_graph

    model, model_dir = tiny_dir
    path = model_dir / "encoder.onnx"
    whole = open_openvino_graph(path, 2)
    tensor = json.loads((model_dir / "manifest.json").read_text())["encoder_image_features"]
    assert tensor.startswith("/image_branch/")
    split = open_openvino_split_graph(path, 2, tensor, head_hint="f32", tail_hint="f32")
    assert [p.name for p in split.get_inputs()] == [p.name for p in whole.get_inputs()]
    assert [p.name for p in split.get_outputs()] == [p.name for p in whole.get_outputs()]
    assert [p.name for p in split.head.get_inputs()] == ["rgb"]
    inputs = random_valid_inputs(model, 2, np.random.default_rng(7))
    feeds = {k: inputs[k] for k in ("rgb", "points", "choose_idx")}
    for level, idx in enumerate(fps_index_chain(inputs["points"], model.config.sa_npoints)):
        feeds[f"fps_idx{level}"] = idx
    for got, want in zip(split.run(None, feeds), whole.run(None, feeds)):
        np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="no tensor named 'nope'"):
        open_openvino_split_graph(path, 2, "nope")


def test_bf16_backbone_of_the_trained_model_keeps_poses_within_the_tolerances(tmp_path):
    """The shipped trained tiny model: OpenVINO with the image backbone in bf16 (the rest f32)
    against onnxruntime fp32 on rendered objects, with the export's int8 criterion (95 % within
    1 deg and 0.5 cm). On a CPU without bf16 units OpenVINO compiles f32 and says so."""
    ov = pytest.importorskip("openvino")
    from mempose.eval.parity import compare_sessions

    model_dir = export_model(SHIPPED_TINY, tmp_path / "tiny", verify=False, log=lambda _: None).out_dir
    unverified = {"allow_unverified": True}  # exported with verify=False: this test compares backends
    has_bf16 = "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        bf16 = PoseSession(model_dir, backend="openvino", precision="bf16", **unverified)
    precisions = {name: graph.inference_precision for name, graph in bf16.sessions.items()}
    assert precisions == {"encoder": ("bf16" if has_bf16 else "f32") + "+f32", "memory_read": "f32",
                          "pose_head": "f32"}
    assert has_bf16 or any("instead of the bf16 hint" in str(w.message) for w in caught)
    record = compare_sessions(PoseSession(model_dir, **unverified), bf16, objects=12)
    assert record["objects"] == 12
    assert record["passed"], record["rotation_deg"]
    # measured rotation max: 0.026 deg with AMX (Xeon), 0.31-0.33 deg with AVX512-BF16 (EPYC), either
    # model; translation max 0.005 / 0.010 cm. Coordinates in bf16 moved rotations by 15 deg.
    assert record["rotation_deg"]["max"] < 0.5 and record["translation_cm"]["max"] < 0.05
