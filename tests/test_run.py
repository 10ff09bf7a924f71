"""mempose-run end to end on real PNG frame folders (NOCS layout and the simple layout), and bad input."""
from __future__ import annotations

import json
import pickle
import re
import shutil
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mempose.data.frames import read_nocs_frame, read_simple_frame
from mempose.data.preprocess import instance_inputs
from mempose.eval.cli import main as eval_main
from mempose.memory_bank import MemoryBank
from mempose.model.network import MemPose
from mempose.runtime.cli import main as run_main


@pytest.fixture(scope="module")
def model_dir(tiny_model_dir):
    """The shared verified tiny export (tests/conftest.py); ``tiny_checkpoint`` is its torch twin."""
    return tiny_model_dir


@pytest.fixture(scope="module")
def nocs_frames(rendered_frames):
    return rendered_frames


def read_jsonl(path: Path) -> list[dict]:
    lines = path.read_text().splitlines()
    return [json.loads(line) for line in lines]


def torch_poses(checkpoint: Path, root: Path, stem: str, seed: int = 0, frame=None) -> dict[int, dict[str, np.ndarray]]:
    """What the torch model predicts for a frame given the same preprocessing (same sampling seed)."""
    model = MemPose.from_checkpoint(checkpoint)
    frame = frame if frame is not None else read_nocs_frame(root, stem)
    rng = np.random.default_rng((seed, zlib.crc32(stem.encode())))
    prepared = [(inst, instance_inputs(frame.rgb, frame.depth_m, frame.mask_of(inst), inst.bbox, frame.intrinsics,
                                       rng=rng)) for inst in frame.instances]
    stack = lambda key, dtype: torch.from_numpy(np.stack([p[key] for _, p in prepared]).astype(dtype))
    cats = torch.tensor([model.config.categories.index(i.category) for i, _ in prepared])
    with torch.no_grad():
        out = model(stack("rgb", np.float32), stack("points", np.float32), stack("choose_idx", np.int64), cats)
    return {inst.instance_id: {k: out[k][n].numpy() for k in ("rotation", "translation", "size")}
            for n, (inst, _) in enumerate(prepared)}


def test_nocs_layout_run_matches_torch_and_writes_every_output(model_dir, tiny_checkpoint, nocs_frames, tmp_path):
    out = tmp_path / "out"
    code = run_main(["--images", str(nocs_frames), "--model", str(model_dir), "--out", str(out), "--vis",
                     "--no-progress"])
    assert code == 0
    records = read_jsonl(out / "poses.jsonl")
    assert len(records) == 4 and all(r["status"] == "ok" for r in records)
    checkpoint = tiny_checkpoint
    for record in records:
        assert set(record["timing_ms"]) >= {"preprocess", "encoder", "memory_read", "pose_head", "postprocess"}
        expected = torch_poses(checkpoint, nocs_frames, record["frame"])
        assert len(record["objects"]) == len(expected) > 0
        for obj in record["objects"]:
            ref = expected[obj["instance_id"]]
            assert np.abs(np.array(obj["R"]) - ref["rotation"]).max() < 1e-4
            assert np.abs(np.array(obj["t"]) - ref["translation"]).max() < 1e-4
            assert np.abs(np.array(obj["size"]) - ref["size"]).max() < 1e-4
            srt = np.array(obj["sRT"])
            assert np.allclose(srt[:3, :3], np.array(obj["R"]) * np.linalg.norm(obj["size"]), atol=1e-6)
            assert np.allclose(srt[3], [0, 0, 0, 1])
    results = sorted((out / "results").glob("results_*.pkl"))
    assert len(results) == 4
    with open(results[0], "rb") as handle:
        first = pickle.load(handle)
    assert {"gt_RTs", "gt_scales", "pred_RTs", "pred_scales", "pred_class_ids", "pred_scores"} <= set(first)
    assert eval_main([str(out / "results"), "--json", str(tmp_path / "metrics.json")]) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert set(metrics) == {"mean", "per_class", "pose_recall", "tied_score_classes"}
    vis = sorted((out / "vis").glob("*.png"))
    assert len(vis) == 4 and cv2.imread(str(vis[0])).shape == (480, 640, 3)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["frames_failed"] == 0 and summary["fps"] > 0
    assert summary["pose_solver"] == "regression"  # the manifest's, as exported by default


def make_simple_layout(nocs_root: Path, target: Path, stem: str) -> None:
    """A user-camera folder built from one rendered NOCS frame (real PNG files)."""
    for sub in ("color", "depth", "masks"):
        (target / sub).mkdir(parents=True, exist_ok=True)
    base = nocs_root / stem
    shutil.copy(f"{base}_color.png", target / "color" / "000000.png")
    shutil.copy(f"{base}_depth.png", target / "depth" / "000000.png")
    mask = cv2.imread(f"{base}_mask.png")[:, :, 2]
    ids = np.where(mask == 255, 0, mask).astype(np.uint8)
    cv2.imwrite(str(target / "masks" / "000000.png"), ids)
    with open(f"{base}_label.pkl", "rb") as handle:
        label = pickle.load(handle)
    names = ("bottle", "bowl", "camera", "can", "laptop", "mug")
    labels = {str(int(i)): names[int(c) - 1] for i, c in zip(label["instance_ids"], label["class_ids"])}
    (target / "labels.json").write_text(json.dumps(labels))
    (target / "camera.json").write_text(json.dumps({"fx": 591.0125, "fy": 590.16775, "cx": 322.525,
                                                    "cy": 244.11084, "depth_scale": 0.001}))


def test_simple_layout_gives_the_same_poses(model_dir, tiny_checkpoint, nocs_frames, tmp_path):
    stem = (nocs_frames / "test_list.txt").read_text().split()[0]
    simple = tmp_path / "capture"
    make_simple_layout(nocs_frames, simple, stem)
    out = tmp_path / "out"
    assert run_main(["--images", str(simple), "--model", str(model_dir), "--out", str(out), "--no-progress"]) == 0
    (record,) = read_jsonl(out / "poses.jsonl")
    assert record["status"] == "ok" and record["frame"] == "000000"
    assert all(o["status"] == "ok" for o in record["objects"]) and record["objects"]
    expected = torch_poses(tiny_checkpoint, simple, "000000",
                           frame=read_simple_frame(simple, "000000"))
    for obj in record["objects"]:
        ref = expected[obj["instance_id"]]
        assert np.abs(np.array(obj["R"]) - ref["rotation"]).max() < 1e-4
        assert np.abs(np.array(obj["t"]) - ref["translation"]).max() < 1e-4
        assert np.abs(np.array(obj["size"]) - ref["size"]).max() < 1e-4


def test_nan_depth_in_simple_layout(model_dir, nocs_frames, tmp_path):
    stem = (nocs_frames / "test_list.txt").read_text().split()[0]
    simple = tmp_path / "capture"
    make_simple_layout(nocs_frames, simple, stem)
    shutil.copy(simple / "color" / "000000.png", simple / "color" / "000001.png")
    shutil.copy(simple / "masks" / "000000.png", simple / "masks" / "000001.png")
    cv2.imwrite(str(simple / "depth" / "000001.tiff"), np.full((480, 640), np.nan, np.float32))
    code, records = run_and_read(model_dir, simple, tmp_path)
    bad = next(r for r in records if r["frame"] == "000001")
    assert code == 1 and bad["status"] == "error" and "nan" in bad["error"].lower()
    assert_others_complete(records, "000001")


def test_update_memory_and_save_memory(model_dir, nocs_frames, tmp_path):
    bank_path = tmp_path / "bank.npz"
    before = MemoryBank.load(model_dir / "memory_bank.npz").state()["bank"]
    code = run_main(["--images", str(nocs_frames), "--model", str(model_dir), "--out", str(tmp_path / "o"),
                     "--update-memory", "--save-memory", str(bank_path), "--no-progress"])
    assert code == 0
    saved = MemoryBank.load(bank_path).state()["bank"]
    assert not np.array_equal(saved, before)
    assert np.array_equal(MemoryBank.load(model_dir / "memory_bank.npz").state()["bank"], before)
    assert run_main(["--images", str(nocs_frames), "--model", str(model_dir), "--out", str(tmp_path / "o2"),
                     "--save-memory", str(model_dir / "memory_bank.npz"), "--no-progress"]) == 2


def copy_frames(nocs_frames: Path, tmp_path: Path) -> tuple[Path, list[str]]:
    root = tmp_path / "frames"
    shutil.copytree(nocs_frames, root)
    stems = (root / "test_list.txt").read_text().split()
    return root, stems


def run_and_read(model_dir: Path, root: Path, tmp_path: Path, *extra: str) -> tuple[int, list[dict]]:
    out = tmp_path / "bad_out"
    code = run_main(["--images", str(root), "--model", str(model_dir), "--out", str(out), "--no-progress",
                     "--overwrite", *extra])
    return code, read_jsonl(out / "poses.jsonl")


def assert_others_complete(records: list[dict], bad_stem: str) -> None:
    others = [r for r in records if r["frame"] != bad_stem]
    assert others and all(r["status"] == "ok" and r["objects"] for r in others)
    assert all("R" in o for r in others for o in r["objects"])


def test_missing_depth_file(model_dir, nocs_frames, tmp_path):
    root, stems = copy_frames(nocs_frames, tmp_path)
    (root / f"{stems[1]}_depth.png").unlink()
    code, records = run_and_read(model_dir, root, tmp_path)
    assert code == 1
    bad = next(r for r in records if r["frame"] == stems[1])
    assert bad["status"] == "error" and f"{Path(stems[1]).name}_depth.png" in bad["error"]
    assert_others_complete(records, stems[1])


def test_corrupt_color_png(model_dir, nocs_frames, tmp_path):
    root, stems = copy_frames(nocs_frames, tmp_path)
    path = root / f"{stems[2]}_color.png"
    path.write_bytes(path.read_bytes()[:200])
    code, records = run_and_read(model_dir, root, tmp_path)
    assert code == 1
    bad = next(r for r in records if r["frame"] == stems[2])
    assert "_color.png" in bad["error"]
    assert_others_complete(records, stems[2])


def test_all_zero_depth(model_dir, nocs_frames, tmp_path):
    root, stems = copy_frames(nocs_frames, tmp_path)
    cv2.imwrite(str(root / f"{stems[0]}_depth.png"), np.zeros((480, 640), np.uint16))
    code, records = run_and_read(model_dir, root, tmp_path)
    bad = next(r for r in records if r["frame"] == stems[0])
    assert code == 1 and bad["status"] == "error" and "depth" in bad["error"].lower()
    assert_others_complete(records, stems[0])


def test_mask_with_too_few_valid_depth_pixels(model_dir, nocs_frames, tmp_path):
    root, stems = copy_frames(nocs_frames, tmp_path)
    mask = cv2.imread(str(root / f"{stems[0]}_mask.png"))
    first_id = int(np.unique(mask[:, :, 2])[0])
    inst = np.argwhere(mask[:, :, 2] == first_id)
    mask[inst[7:, 0], inst[7:, 1]] = 255  # the object's mask keeps only 7 pixels
    cv2.imwrite(str(root / f"{stems[0]}_mask.png"), mask)
    code, records = run_and_read(model_dir, root, tmp_path)
    frame = next(r for r in records if r["frame"] == stems[0])
    obj = next(o for o in frame["objects"] if o["instance_id"] == first_id)
    assert obj["status"] == "error" and "valid depth pixels" in obj["error"]
    assert any(o["status"] == "ok" for o in frame["objects"])  # the frame's other objects still get poses
    assert code == 0 or frame["status"] == "ok"
    assert_others_complete(records, stems[0])


def test_unknown_category_in_simple_layout(model_dir, nocs_frames, tmp_path):
    stem = (nocs_frames / "test_list.txt").read_text().split()[0]
    simple = tmp_path / "capture"
    make_simple_layout(nocs_frames, simple, stem)
    labels = json.loads((simple / "labels.json").read_text())
    first = sorted(labels)[0]
    labels[first] = "teapot"
    (simple / "labels.json").write_text(json.dumps(labels))
    code, records = run_and_read(model_dir, simple, tmp_path)
    (record,) = records
    teapot = next(o for o in record["objects"] if o["instance_id"] == int(first))
    assert teapot["status"] == "error" and "teapot" in teapot["error"]
    others = [o for o in record["objects"] if o["instance_id"] != int(first)]
    assert others and all(o["status"] == "ok" for o in others)
    assert code == 0 and record["status"] == "ok"


def test_frames_of_different_sizes(model_dir, nocs_frames, tmp_path):
    root, stems = copy_frames(nocs_frames, tmp_path)
    depth = cv2.imread(str(root / f"{stems[3]}_depth.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(root / f"{stems[3]}_depth.png"), cv2.resize(depth, (320, 240), interpolation=cv2.INTER_NEAREST))
    code, records = run_and_read(model_dir, root, tmp_path)
    bad = next(r for r in records if r["frame"] == stems[3])
    assert code == 1 and bad["status"] == "error" and "size" in bad["error"].lower()
    assert_others_complete(records, stems[3])


def test_object_at_image_border_is_processed(model_dir, nocs_frames, tmp_path):
    root, stems = copy_frames(nocs_frames, tmp_path)
    stem = stems[0]
    for suffix in ("_color.png", "_depth.png", "_mask.png"):
        path = root / f"{stem}{suffix}"
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        shifted = np.zeros_like(image) if suffix != "_mask.png" else np.full_like(image, 255)
        mask = cv2.imread(str(root / f"{stem}_mask.png"))[:, :, 2]
        ys, xs = np.nonzero(mask != 255)
        dx = 639 - xs.max()  # push the right-most object against the right border
        shifted[:, dx:] = image[:, : image.shape[1] - dx]
        cv2.imwrite(str(path), shifted)
    with open(root / f"{stem}_label.pkl", "rb") as handle:
        label = pickle.load(handle)
    label["bboxes"] = np.asarray(label["bboxes"]).copy()
    label["bboxes"][:, [1, 3]] = np.clip(label["bboxes"][:, [1, 3]] + dx, 0, 640)
    with open(root / f"{stem}_label.pkl", "wb") as handle:
        pickle.dump(label, handle)
    code, records = run_and_read(model_dir, root, tmp_path)
    frame = next(r for r in records if r["frame"] == stem)
    assert frame["status"] == "ok"
    assert any(o["status"] == "ok" and o["bbox"][3] >= 639 for o in frame["objects"])


def test_strict_stops_at_first_failure(model_dir, nocs_frames, tmp_path):
    root, stems = copy_frames(nocs_frames, tmp_path)
    (root / f"{stems[0]}_depth.png").unlink()
    code, records = run_and_read(model_dir, root, tmp_path, "--strict")
    assert code == 1 and len(records) == 1 and records[0]["status"] == "error"


def test_usage_errors_and_bad_model_dir(model_dir, nocs_frames, tmp_path, capsys):
    assert run_main(["--images", str(tmp_path / "nothing"), "--model", str(model_dir), "--no-progress"]) == 2
    broken = tmp_path / "broken_model"
    shutil.copytree(model_dir, broken)
    (broken / "encoder.onnx").write_bytes(b"\0" * 100)
    assert run_main(["--images", str(nocs_frames), "--model", str(broken), "--out", str(tmp_path / "o"),
                     "--no-progress"]) == 2
    assert "encoder.onnx" in capsys.readouterr().err
    assert run_main(["--images", str(nocs_frames), "--model", str(model_dir), "--intrinsics", "1,2,3",
                     "--no-progress"]) == 2
    out = tmp_path / "o3"
    assert run_main(["--images", str(nocs_frames), "--model", str(model_dir), "--out", str(out), "--no-progress"]) == 0
    assert run_main(["--images", str(nocs_frames), "--model", str(model_dir), "--out", str(out), "--no-progress"]) == 2
    assert len(read_jsonl(out / "poses.jsonl")) == 4  # the earlier run's output was not clobbered


def test_run_poses_equal_predictor_predict_with_the_frame_seed(model_dir, nocs_frames, tmp_path):
    """mempose-run is Predictor.predict per frame with seed=(--seed, crc32(frame name)), label boxes as crops."""
    from mempose import Predictor
    from mempose.runtime.predictor import InstanceMask

    out = tmp_path / "out"
    assert run_main(["--images", str(nocs_frames), "--model", str(model_dir), "--out", str(out), "--seed", "3",
                     "--no-progress"]) == 0
    predictor = Predictor(model_dir, seed=3)
    for record in reversed(read_jsonl(out / "poses.jsonl")):  # another order: each frame's poses are its own
        frame = read_nocs_frame(nocs_frames, record["frame"])
        items = [InstanceMask(frame.mask_of(i), i.category, i.score, i.instance_id, i.bbox) for i in frame.instances]
        poses = predictor.predict(frame.rgb, frame.depth_m, frame.intrinsics, items,
                                  seed=(3, zlib.crc32(record["frame"].encode())))
        assert [o["instance_id"] for o in record["objects"]] == [p.instance_id for p in poses]
        for obj, pose in zip(record["objects"], poses):
            assert obj["status"] == "ok" and pose.ok
            for key in ("R", "t", "size", "T", "sRT"):
                np.testing.assert_array_equal(np.array(obj[key]), getattr(pose, key), err_msg=key)


def test_every_line_records_its_files_camera_and_both_pose_forms(model_dir, nocs_frames, tmp_path):
    from mempose.runtime.cli import build_parser

    out = tmp_path / "out"
    assert run_main(["--images", str(nocs_frames), "--model", str(model_dir), "--out", str(out), "--no-progress",
                     "--max-depth", "2.5"]) == 0
    for record in read_jsonl(out / "poses.jsonl"):
        stem = record["frame"]
        assert record["files"] == {"color": f"{stem}_color.png", "depth": f"{stem}_depth.png",
                                   "mask": f"{stem}_mask.png", "label": f"{stem}_label.pkl"}
        assert all((nocs_frames / path).is_file() for path in record["files"].values())
        frame = read_nocs_frame(nocs_frames, stem)
        assert record["intrinsics"] == frame.intrinsics.to_dict() and record["depth_scale"] == 0.001
        assert record["warnings"] == []
        assert "sampling" in record["timing_ms"] and "fps" not in record["timing_ms"]
        for obj in record["objects"]:
            rigid = np.array(obj["T"])
            np.testing.assert_array_equal(rigid[:3, :3], obj["R"])
            np.testing.assert_array_equal(rigid[:3, 3], obj["t"])
            np.testing.assert_array_equal(rigid[3], [0, 0, 0, 1])
    summary = json.loads((out / "summary.json").read_text())
    assert "sampling" in summary["median_ms"] and "fps" not in summary["median_ms"]
    options = {action.dest for action in build_parser()._actions if action.dest not in ("help", "version")}
    assert set(summary["settings"]) == options  # every option's value
    assert summary["settings"]["max_depth"] == 2.5 and summary["max_depth"] == 2.5
    assert summary["warnings"] == 0


def test_help_shows_every_default_and_choice_without_markup(capsys):
    from mempose.runtime.cli import build_parser

    with pytest.raises(SystemExit) as done:
        run_main(["--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert "``" not in text and text.startswith("usage: mempose-run")
    entries = {entry.split()[0].rstrip(","): " ".join(entry.split())
               for entry in re.split(r"\n  (?=-)", text.split("options:", 1)[1]) if entry.strip()}
    for action in build_parser()._actions:
        if action.dest in ("help", "version"):
            continue
        entry = entries[action.option_strings[0]]
        assert action.help and len(entry.split()) > 2, action.dest
        if action.choices:
            assert all(str(choice) in entry for choice in action.choices), entry
        if action.default not in (None, False):
            assert f"default: {action.default}" in entry, entry


def test_results_pickle_class_ids_are_nocs_ids_by_name():
    """pred_class_ids come from the category name (NOCS numbering), never from the model's own order."""
    from mempose.data.frames import Frame
    from mempose.data.preprocess import REAL275
    from mempose.runtime.runner import results_record

    pose = {"status": "ok", "bbox": [0, 0, 4, 4], "score": 0.5, "sRT": np.eye(4).tolist(), "size": [0.1, 0.2, 0.3]}
    objects = [{**pose, "category": "mug"}, {**pose, "category": "bottle"}, {**pose, "category": "teapot"},
               {**pose, "category": "can", "status": "error"}]
    frame = Frame("scene_1/0000", np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.float32),
                  np.zeros((4, 4), np.int32), [], REAL275)
    record = results_record(frame, objects)
    assert record["pred_class_ids"].tolist() == [6, 1]  # a category outside NOCS cannot be scored there
    assert len(record["pred_RTs"]) == len(record["pred_scores"]) == len(record["pred_bboxes"]) == 2


def test_quiet_prints_the_result_line_only_and_no_bar_off_a_terminal(model_dir, nocs_frames, tmp_path, capsys):
    assert run_main(["--images", str(nocs_frames), "--model", str(model_dir), "--out", str(tmp_path / "out"),
                     "--quiet"]) == 0
    captured = capsys.readouterr()
    (line,) = captured.out.splitlines()
    assert line.startswith("frames 4 (failed 0), objects ") and line.endswith(" FPS")
    assert captured.err == ""  # stderr is no terminal here: no progress bar
