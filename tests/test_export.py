"""mempose-export: the three graphs + NumPy bank reproduce torch forward; bad model dirs fail clearly."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from mempose.export.cli import main as export_main
from mempose.export.exporter import export_model, random_valid_inputs
from mempose.geometry.fps import fps_index_chain
from mempose.memory_bank import MemoryBank
from mempose.model.config import get_preset
from mempose.model.network import MemPose
from mempose.runtime.manifest import ManifestError, load_manifest, sha256_of, write_manifest
from mempose.runtime.session import PoseSession

POSE_KEYS = ("rotation", "translation", "size")


def prepared_model(preset: str, seed: int = 0) -> MemPose:
    """A model whose memory is warm for categories 0-3, almost full for 4 (fill 90) and empty for 5,
    so a sequence exercises merging, the end of warm-up and skipped reads."""
    torch.manual_seed(seed)
    model = MemPose(get_preset(preset))
    mem = model.memory
    with torch.no_grad():
        mem.bank.copy_(torch.nn.functional.layer_norm(torch.randn(mem.bank.shape), (mem.entry_dim,)))
        mem.fill.copy_(torch.tensor([mem.length] * 4 + [mem.length - 6, 0]))
        mem.bank[4, mem.length - 6:] = 0
        mem.bank[5] = 0
    return model.eval()


def bank_state(session: PoseSession) -> dict[str, np.ndarray]:
    return session.bank.state()


def run_sequence(model: MemPose, model_dir: Path, mode: str, frames: int, batch: int, seed: int) -> dict[str, float]:
    torch_model = MemPose.from_checkpoint(model_dir.parent / "ckpt.pt")
    torch_model.set_inference_memory(mode)
    session = PoseSession(model_dir, memory_mode=mode)
    rng = np.random.default_rng(seed)
    worst = {k: 0.0 for k in (*POSE_KEYS, "bank")}
    for _ in range(frames):
        inputs = random_valid_inputs(torch_model, batch, rng)
        noise = rng.random((batch, torch_model.memory.length), dtype=np.float32)
        fps = fps_index_chain(inputs["points"], torch_model.config.sa_npoints)
        with torch.no_grad():
            ref = torch_model(torch.from_numpy(inputs["rgb"]), torch.from_numpy(inputs["points"]),
                              torch.from_numpy(inputs["choose_idx"]), torch.from_numpy(inputs["category"]),
                              noise=torch.from_numpy(noise))  # torch computes its own FPS chain
        got = session.predict(inputs["rgb"], inputs["points"], inputs["choose_idx"], inputs["category"],
                              fps_idx=fps, noise=noise)
        for key in POSE_KEYS:
            worst[key] = max(worst[key], float(np.abs(getattr(got, key) - ref[key].numpy()).max()))
        state = bank_state(session)
        worst["bank"] = max(worst["bank"], float(np.abs(state["bank"] - torch_model.memory.bank.numpy()).max()))
        assert np.array_equal(state["fill"], torch_model.memory.fill.numpy())
        assert np.array_equal(state["fifo_ptr"], torch_model.memory.fifo_ptr.numpy())
    return worst


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    model = prepared_model("tiny")
    model.save_checkpoint(root / "ckpt.pt")
    report = export_model(root / "ckpt.pt", verify=True, verify_frames=2, log=lambda _: None)
    return model, report


def assert_image_features_named(manifest: dict, encoder) -> None:
    """The named tensor is produced and read inside the image branch (the read is the pixel sampling)."""
    name = manifest["encoder_image_features"]
    producer = next(n for n in encoder.graph.node if name in n.output)
    assert producer.name.startswith("/image_branch/")
    readers = [n for n in encoder.graph.node if name in n.input]
    assert readers and all(n.name.startswith("/image_branch/") for n in readers)


def test_export_writes_valid_graphs_and_manifest(tiny_export):
    model, report = tiny_export
    out = report.out_dir
    assert out.name == "ckpt" and report.verified is True
    assert max(report.max_diffs.values()) <= 1e-4
    manifest = load_manifest(out)
    assert manifest.categories == list(model.config.categories)
    assert manifest.data["opset"] == 17 and manifest.data["verification"]["passed"] is True
    assert manifest.data["status"] == "complete"
    assert sorted(p.name for p in out.parent.iterdir()) == ["ckpt", "ckpt.pt"]  # no staging directory left
    assert manifest.preprocessing["rgb_mean"] == [0.485, 0.456, 0.406]
    for name in ("encoder", "memory_read", "pose_head"):
        spec = manifest.graph(name)
        graph = onnx.load(str(out / spec.file))
        onnx.checker.check_model(graph, full_check=True)
        assert {n.domain for n in graph.graph.node} <= {"", "ai.onnx"}
        assert [i.name for i in graph.graph.input] == [t.name for t in spec.inputs]
        for value in graph.graph.input:  # dynamic batch axis everywhere
            assert value.type.tensor_type.shape.dim[0].dim_param == "batch"
    encoder = onnx.load(str(out / "encoder.onnx"))
    assert "Loop" not in {n.op_type for n in encoder.graph.node}  # FPS indices are inputs
    # the image backbone's output, where a bf16 backend switches back to f32
    assert_image_features_named(manifest.data, encoder)
    bank = MemoryBank.load(out / "memory_bank.npz")
    assert np.array_equal(bank.state()["bank"], model.memory.bank.numpy())
    for name, info in manifest.data["files"].items():
        assert sha256_of(out / name) == info["sha256"]


@pytest.mark.parametrize("mode", ["frozen", "update"])
def test_tiny_pipeline_matches_torch_over_20_frames(tiny_export, mode):
    model, report = tiny_export
    worst = run_sequence(model, report.out_dir, mode, frames=20, batch=3, seed=11)
    assert max(worst[k] for k in POSE_KEYS) <= 1e-4, worst
    assert worst["bank"] <= 1e-6, worst


def test_updating_mode_really_changes_the_bank(tiny_export):
    _, report = tiny_export
    session = PoseSession(report.out_dir, memory_mode="update")
    before = bank_state(session)
    rng = np.random.default_rng(0)
    inputs = random_valid_inputs(MemPose(get_preset("tiny")), 2, rng)
    inputs["category"] = np.array([4, 5])
    session.predict(inputs["rgb"], inputs["points"], inputs["choose_idx"], inputs["category"])
    after = bank_state(session)
    assert after["fill"][4] == before["fill"][4] + 1 and after["fill"][5] == 1
    frozen = PoseSession(report.out_dir)
    frozen.predict(inputs["rgb"], inputs["points"], inputs["choose_idx"], inputs["category"])
    assert np.array_equal(bank_state(frozen)["bank"], before["bank"])


@pytest.mark.slow
def test_vits14_pipeline_matches_torch(tmp_path):
    model = prepared_model("vits14", seed=1)
    model.save_checkpoint(tmp_path / "ckpt.pt")
    report = export_model(tmp_path / "ckpt.pt", verify=True, verify_frames=1, log=lambda _: None)
    assert report.verified
    assert_image_features_named(load_manifest(report.out_dir).data, onnx.load(str(report.out_dir / "encoder.onnx")))
    for mode in ("frozen", "update"):
        worst = run_sequence(model, report.out_dir, mode, frames=20, batch=1, seed=5)
        assert max(worst[k] for k in POSE_KEYS) <= 1e-4, (mode, worst)
        assert worst["bank"] <= 1e-6, (mode, worst)


def copy_model_dir(report, tmp_path) -> Path:
    target = tmp_path / "model"
    shutil.copytree(report.out_dir, target)
    return target


def rehash(model_dir: Path) -> None:
    data = json.loads((model_dir / "manifest.json").read_text())
    data["files"] = list(data["files"])
    write_manifest(model_dir, data)


def test_sha256_mismatch_is_refused(tiny_export, tmp_path):
    model_dir = copy_model_dir(tiny_export[1], tmp_path)
    blob = bytearray((model_dir / "pose_head.onnx").read_bytes())
    blob[-10] ^= 0xFF  # same size, different content
    (model_dir / "pose_head.onnx").write_bytes(bytes(blob))
    with pytest.raises(ManifestError, match=r"pose_head\.onnx: sha256 does not match"):
        PoseSession(model_dir)


def test_truncated_onnx_is_refused(tiny_export, tmp_path):
    model_dir = copy_model_dir(tiny_export[1], tmp_path)
    path = model_dir / "encoder.onnx"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ManifestError, match=r"encoder\.onnx: size .* does not match"):
        PoseSession(model_dir)
    rehash(model_dir)  # even with a manifest that agrees, the graph itself is unreadable
    with pytest.raises(ManifestError, match=r"encoder\.onnx: onnxruntime cannot load the graph"):
        PoseSession(model_dir)


def test_bank_of_wrong_shape_is_refused(tiny_export, tmp_path):
    model_dir = copy_model_dir(tiny_export[1], tmp_path)
    cats = load_manifest(model_dir).categories
    MemoryBank.empty(6, 48, 64, categories=cats).save(model_dir / "memory_bank.npz")
    rehash(model_dir)
    with pytest.raises(ManifestError, match=r"memory_bank\.npz.*\(6, 48, 64\).*\(6, 96, 64\)"):
        PoseSession(model_dir)


def test_missing_manifest_and_missing_file(tiny_export, tmp_path):
    model_dir = copy_model_dir(tiny_export[1], tmp_path)
    (model_dir / "memory_read.onnx").unlink()
    with pytest.raises(ManifestError, match=r"memory_read\.onnx: file listed in the manifest is missing"):
        PoseSession(model_dir)
    (model_dir / "manifest.json").unlink()
    with pytest.raises(ManifestError, match="no manifest.json"):
        PoseSession(model_dir)


def test_export_cli_exit_codes(tmp_path, capsys):
    assert export_main([str(tmp_path / "nope.pt")]) == 2
    assert "checkpoint file not found" in capsys.readouterr().err
    (tmp_path / "junk.pt").write_bytes(b"junk")
    assert export_main([str(tmp_path / "junk.pt"), "-o", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out").exists()


def test_no_memory_model_exports_and_runs(tmp_path):
    torch.manual_seed(3)
    model = MemPose(get_preset("tiny").replace(memory_length=0)).eval()
    model.save_checkpoint(tmp_path / "base.pt")
    report = export_model(tmp_path / "base.pt", verify=True, verify_frames=1, log=lambda _: None)
    assert report.verified
    session = PoseSession(report.out_dir)
    assert session.bank is None and not (report.out_dir / "memory_bank.npz").exists()


def test_runtime_imports_without_torch_or_onnx():
    code = (
        "import sys\n"
        "sys.modules['torch'] = None\n"  # any 'import torch' now raises ImportError
        "import mempose.runtime.session, mempose.geometry.fps, mempose.runtime.manifest, mempose.memory_bank\n"
        "assert 'onnx' not in sys.modules, 'the runtime must not import onnx'\n"
        "print('ok')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
