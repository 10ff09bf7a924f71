"""Issue 15's last mile: the HouseCat6D and Wild6D layouts through training, ``mempose-run`` and
``mempose-eval``, on real files written by the tests (ray-cast boxes, ``tests/box_scenes.py``, in each
dataset's layout by the reader tests' writers).

(a) HouseCat6D: ``mempose-train --categories housecat6d`` two iterations on two training scenes,
``mempose-export`` (verified; bank (10, L, C)), ``mempose-run --images <dataset root>`` (layout
auto-detected) and ``mempose-eval --protocol housecat6d`` (seven columns over its ten classes).
(b) Wild6D: the session's tiny NOCS model (``tiny_model_dir``) through ``mempose-run`` and
``mempose-eval --protocol wild6d`` (IoU50 and four pose columns over its five classes).

The training items of a HouseCat6D root: the set's network indices, the label poses and the pose-only
``point_mask`` (mask-bleed points behind the object are outliers).

Both: each run's ``results_*.pkl`` with its predictions replaced by its own ground truth score 100 for
the classes present under the layout's protocol, so the class ids and the ground truth a run writes
are the ones the protocol reads. Refusals (a model of another set, flags the layouts lack, a training
root of another set) are one line, exit 2, before any output. Train and export run as console scripts
in subprocesses; run and eval in-process through ``main(argv)``.
"""
from __future__ import annotations

import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_housecat6d import scene_boxes
from test_housecat6d import write_frame as write_housecat6d_frame
from test_wild6d import write_sequence as write_wild6d_sequence

from mempose.categories import HOUSECAT6D, NOCS
from mempose.data.wild6d import WILD6D_CATEGORIES
from mempose.eval.cli import main as eval_main
from mempose.runtime.cli import main as run_main
from mempose.runtime.outputs import SETTINGS_FILE

BIN = Path(sys.executable).parent
SEVEN_COLUMNS = ["IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm"]
WILD6D_COLUMNS = ["IoU50", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm"]
# HouseCat6D class ids (housecat6d set: box 1, bottle 2, can 3, cup 4, remote 5, ..., glass 8) of the two
# boxes of each frame: (scene, frame) -> ids
HOUSECAT6D_FRAMES = {
    ("scene01", "000000"): (8, 1),
    ("scene01", "000001"): (2, 3),
    ("scene02", "000000"): (4, 5),
    ("test_scene1", "000000"): (8, 2),
    ("test_scene1", "000001"): (1, 4),
}


def run_tool(tool: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    done = subprocess.run([str(BIN / tool), *args], capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{tool} {' '.join(args)}\n{done.stdout}\n{done.stderr}"
    return done


def read_results(run: Path) -> list[dict]:
    records = []
    for path in sorted(run.rglob("results_*.pkl")):
        with open(path, "rb") as handle:
            records.append(pickle.load(handle))  # written by mempose-run in this test
    return records


def gt_as_predictions(records: list[dict]) -> list[dict]:
    """The records with every prediction replaced by the frame's ground truth (score 1)."""
    out = []
    for record in records:
        copy = dict(record)
        count = len(record["gt_class_ids"])
        copy.update(pred_class_ids=record["gt_class_ids"].copy(), pred_bboxes=record["gt_bboxes"].copy(),
                    pred_scores=np.ones(count, np.float32), pred_RTs=record["gt_RTs"].astype(np.float32),
                    pred_scales=record["gt_scales"].astype(np.float32))
        out.append(copy)
    return out


def evaluate_json(results: Path, protocol: str, out: Path, capsys) -> tuple[dict, str]:
    assert eval_main([str(results), "--protocol", protocol, "--json", str(out), "--no-progress"]) == 0
    return json.loads(out.read_text()), capsys.readouterr().out


def one_line_refusal(argv: list[str], capsys) -> str:
    assert run_main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and len(captured.err.splitlines()) == 1, captured.err
    return captured.err


# ------------------------------------------------------------------------------------- HouseCat6D
@pytest.fixture(scope="module")
def housecat6d_root(tmp_path_factory) -> Path:
    """Three scenes in the HouseCat6D layout: scene01, scene02 (training) and test_scene1."""
    root = tmp_path_factory.mktemp("housecat6d") / "HouseCat6D"
    for (scene, name), class_ids in HOUSECAT6D_FRAMES.items():
        write_housecat6d_frame(root / scene, name, scene_boxes(), class_ids=class_ids)
    return root


@pytest.fixture(scope="module")
def housecat6d_pipeline(housecat6d_root, tmp_path_factory) -> dict:
    work = tmp_path_factory.mktemp("housecat6d_pipeline")
    ckpt = work / "ckpt.pt"
    run_tool("mempose-train", "--data", str(housecat6d_root / "scene01"), "--data", str(housecat6d_root / "scene02"),
             "--categories", "housecat6d", "--iters", "2", "--batch", "2", "--out", str(ckpt), "--threads", "1",
             "--no-progress", "--save-every", "2")
    model = work / "model"
    export = run_tool("mempose-export", str(ckpt), "-o", str(model), "--verify-frames", "1")
    run = work / "run"
    assert run_main(["--model", str(model), "--images", str(housecat6d_root), "--out", str(run), "--no-progress",
                     "--threads", "1", "-q"]) == 0
    return {"ckpt": ckpt, "model": model, "run": run, "export_stdout": export.stdout, "work": work}


@pytest.mark.slow
def test_housecat6d_model_trains_on_the_layout_and_exports_verified_with_k_10(housecat6d_pipeline):
    from mempose.memory_bank import MemoryBank
    from mempose.model.checkpoint import read_checkpoint
    from mempose.runtime.manifest import load_manifest

    payload = read_checkpoint(housecat6d_pipeline["ckpt"])
    assert payload["config"]["category_set"] == HOUSECAT6D.to_dict()
    assert payload["train_meta"]["iterations"] == 2
    manifest = load_manifest(housecat6d_pipeline["model"])
    assert manifest.verification is not None and manifest.verification["passed"] is True
    assert "verified against torch" in housecat6d_pipeline["export_stdout"]
    assert manifest.category_set == HOUSECAT6D
    memory = manifest.memory
    bank = MemoryBank.load(manifest.path(memory["file"]), expected_shape=(10, memory["length"], memory["dim"]),
                           expected_categories=list(HOUSECAT6D.names))
    assert bank.state()["bank"].shape == (10, memory["length"], memory["dim"])


@pytest.mark.slow
def test_housecat6d_run_is_auto_detected_and_poses_every_labelled_object(housecat6d_pipeline):
    run = housecat6d_pipeline["run"]
    settings = json.loads((run / SETTINGS_FILE).read_text())
    assert settings["layout"] == "housecat6d"
    lines = [json.loads(line) for line in (run / "poses.jsonl").read_text().splitlines()]
    assert [line["frame"] for line in lines] == [f"{scene}/{name}" for scene, name in sorted(HOUSECAT6D_FRAMES)]
    for line in lines:
        scene, name = line["frame"].split("/")
        expected = [HOUSECAT6D.by_class_id(c).name for c in HOUSECAT6D_FRAMES[(scene, name)]]
        assert line["status"] == "ok", line["error"]
        assert [o["category"] for o in line["objects"]] == expected
        assert all(o["status"] == "ok" and np.isfinite(np.asarray(o["sRT"])).all() for o in line["objects"])
        assert line["files"]["intrinsics"] == f"{scene}/intrinsics.txt"
        assert line["intrinsics"]["fx"] == 210.0  # the scene's intrinsics.txt (tests/test_housecat6d.py)
    records = read_results(run)
    assert len(records) == len(HOUSECAT6D_FRAMES)
    for record, (scene, name) in zip(records, sorted(HOUSECAT6D_FRAMES)):
        ids = list(HOUSECAT6D_FRAMES[(scene, name)])
        assert record["gt_class_ids"].tolist() == ids and record["pred_class_ids"].tolist() == ids


@pytest.mark.slow
def test_housecat6d_protocol_scores_the_run_over_its_ten_classes(housecat6d_pipeline, tmp_path, capsys):
    table, printed = evaluate_json(housecat6d_pipeline["run"], "housecat6d", tmp_path / "table.json", capsys)
    assert table["protocol"] == "housecat6d" and table["category_set"] == HOUSECAT6D.label
    assert list(table["per_class"]) == list(HOUSECAT6D.names)
    assert list(table["mean"]) == SEVEN_COLUMNS
    header = next(line for line in printed.splitlines() if line.startswith("| class |"))
    assert header == "| class | IoU25 | IoU50 | IoU75 | 5°2cm | 5°5cm | 10°2cm | 10°5cm |"
    ap_part, _, recall_part = printed.partition("has the same score")  # ground-truth masks: tied scores
    assert sum(line.startswith("| ") for line in ap_part.splitlines()) == 1 + 1 + 10  # header, mean, classes
    assert sum(line.startswith("| ") for line in recall_part.splitlines()) == 1 + 1 + 10
    assert "| class | 5°2cm | 5°5cm | 10°2cm | 10°5cm |" in recall_part.splitlines()
    present = {HOUSECAT6D.by_class_id(c).name for ids in HOUSECAT6D_FRAMES.values() for c in ids}
    for name, row in table["per_class"].items():
        if name in present:
            assert all(v is not None and 0.0 <= v <= 100.0 for v in row.values()), (name, row)
        else:  # no ground truth of this class: it scores 0 (and counts in the mean over ten)
            assert all(v == 0.0 for v in row.values()), (name, row)
    # The run's own ground truth as its predictions: 100 for every class present.
    perfect = tmp_path / "perfect.pkl"
    with open(perfect, "wb") as handle:
        pickle.dump(gt_as_predictions(read_results(housecat6d_pipeline["run"])), handle)
    table, _ = evaluate_json(perfect, "housecat6d", tmp_path / "perfect.json", capsys)
    for name in present:
        assert all(v == pytest.approx(100.0) for v in table["per_class"][name].values()), name
    assert all(v == pytest.approx(100.0 * len(present) / 10) for v in table["mean"].values())


def test_housecat6d_frames_with_a_nocs_model_are_refused_naming_both_sets(housecat6d_root, tiny_model_dir,
                                                                         tmp_path, capsys):
    out = tmp_path / "out"
    message = one_line_refusal(["--model", str(tiny_model_dir), "--images", str(housecat6d_root), "--out",
                                str(out), "--no-progress"], capsys)
    assert HOUSECAT6D.label in message and NOCS.label in message and "housecat6d layout" in message
    assert not out.exists()


@pytest.mark.parametrize("flags, named", [
    (["--detections", "DIR"], "--detections does not apply to the housecat6d layout"),
    (["--segmentation", "DIR"], "--segmentation does not apply to the housecat6d layout"),
    (["--intrinsics", "500,500,80,60"], "--intrinsics / --camera does not apply to the housecat6d layout"),
])
def test_flags_the_housecat6d_layout_lacks_are_refused(housecat6d_root, tiny_model_dir, tmp_path, capsys, flags,
                                                       named):
    flags = [str(tmp_path) if f == "DIR" else f for f in flags]
    out = tmp_path / "out"
    message = one_line_refusal(["--model", str(tiny_model_dir), "--images", str(housecat6d_root), "--out", str(out),
                                "--no-progress", *flags], capsys)
    assert named in message
    assert not out.exists()


def test_training_refuses_a_housecat6d_root_for_a_nocs_model(housecat6d_root, tmp_path, capsys):
    from mempose.train.cli import main as train_main

    ckpt = tmp_path / "ckpt.pt"
    assert train_main(["--data", str(housecat6d_root / "scene01"), "--iters", "1", "--batch", "1", "--out",
                       str(ckpt), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and HOUSECAT6D.label in err and NOCS.label in err, err
    assert not ckpt.exists()


def bleed_into_first_box(scene: Path, name: str, depth_m: float = 1.2) -> int:
    """Label the background pixels inside the first box's label bbox as that box (depth ``depth_m``, behind
    it): the mask bleed a pose-only inlier test must catch. Returns the number of such pixels."""
    import cv2

    with open(scene / "labels" / f"{name}_label.pkl", "rb") as handle:
        label = pickle.load(handle)  # written by this test
    y1, x1, y2, x2 = label["bboxes"][0]
    mask = cv2.imread(str(scene / "instance" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(scene / "depth" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
    window = np.zeros(mask.shape[:2], bool)
    window[y1:y2, x1:x2] = True
    bleed = window & (mask[:, :, 2] == 0)
    mask[bleed, 2] = 1
    depth[bleed] = round(depth_m * 1000)
    cv2.imwrite(str(scene / "instance" / f"{name}.png"), mask)
    cv2.imwrite(str(scene / "depth" / f"{name}.png"), depth)
    return int(bleed.sum())


def test_training_items_of_a_housecat6d_root(tmp_path):
    """Items read by the HouseCat6D reader with the housecat6d set's network indices and labels, and the
    pose-only point_mask: the mask-bleed points behind the object are outliers, the box's are inliers."""
    from mempose.train.dataset import NocsTrainDataset, canonical_symmetric_rotation

    scene = tmp_path / "scene07"
    boxes = scene_boxes()
    write_housecat6d_frame(scene, "000000", boxes[:1], class_ids=(8,))  # glass: y-symmetric
    write_housecat6d_frame(scene, "000001", boxes[1:], class_ids=(1,))  # box: not symmetric
    assert bleed_into_first_box(scene, "000000") > 50
    # no hole filling: its dilation would pull the box's nearer depth over the small bleed region
    dataset = NocsTrainDataset(scene, categories=HOUSECAT6D, augment=False, num_points=256, fill_holes=False)
    assert dataset.root_layouts == ["housecat6d"] and [s for _, s in dataset.frames] == ["000000", "000001"]
    glass, box = dataset[0], dataset[1]
    assert int(glass["category"]) == HOUSECAT6D.index("glass") == 7
    assert int(box["category"]) == HOUSECAT6D.index("box") == 0
    np.testing.assert_allclose(glass["rotation"].numpy(), canonical_symmetric_rotation(boxes[0].rotation),
                               atol=1e-5)
    np.testing.assert_allclose(box["rotation"].numpy(), boxes[1].rotation, atol=1e-5)
    np.testing.assert_allclose(box["translation"].numpy(), boxes[1].translation, atol=1e-6)
    np.testing.assert_allclose(box["size"].numpy(), boxes[1].extents, rtol=1e-5)
    behind = glass["points"][:, 2].numpy() > 1.0  # the bleed pixels' depth 1.2 m, the box's < 0.9 m
    assert 0 < behind.sum() < len(behind)
    assert np.array_equal(glass["point_mask"].numpy(), ~behind)
    assert bool(box["point_mask"].all())  # every point on the box's surface
    # Held-out validation reads the same frames (the set's indices, GT poses).
    from mempose.train.validate import load_heldout

    heldout = load_heldout([scene], HOUSECAT6D, num_points=256, image_size=dataset.image_size)
    assert heldout.category.tolist() == [7, 0] and heldout.categories == HOUSECAT6D.names


def test_training_dataset_refuses_a_housecat6d_root_of_another_set_or_with_intrinsics(housecat6d_root):
    from mempose.conventions import Intrinsics
    from mempose.train.dataset import NocsTrainDataset

    with pytest.raises(ValueError, match=r"numbered by the category set housecat6d v1; the model's set is nocs v1"):
        NocsTrainDataset(housecat6d_root)
    with pytest.raises(ValueError, match="has its own intrinsics per scene"):
        NocsTrainDataset(housecat6d_root, categories=HOUSECAT6D, intrinsics=Intrinsics(500.0, 500.0, 80.0, 60.0))
    dataset = NocsTrainDataset(housecat6d_root, categories=HOUSECAT6D)
    assert [s for _, s in dataset.frames] == [f"{scene}/{name}" for scene, name in sorted(HOUSECAT6D_FRAMES)]


# ----------------------------------------------------------------------------------------- Wild6D
@pytest.fixture(scope="module")
def wild6d_root(tmp_path_factory) -> Path:
    """Two sequences of the Wild6D test set (bottle: frames 0, 1 annotated; mug: frames 0, 3)."""
    root = tmp_path_factory.mktemp("wild6d") / "test_set"
    write_wild6d_sequence(root, "bottle", "0001", "1")
    write_wild6d_sequence(root, "mug", "0042", "2", masked=(0, 3), annotated=4)
    return root


@pytest.fixture(scope="module")
def wild6d_run(wild6d_root, tiny_model_dir, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("wild6d_run") / "run"
    assert run_main(["--model", str(tiny_model_dir), "--images", str(wild6d_root), "--out", str(run),
                     "--no-progress", "--threads", "1", "-q"]) == 0
    return run


def test_wild6d_run_with_a_nocs_model(wild6d_run):
    settings = json.loads((wild6d_run / SETTINGS_FILE).read_text())
    assert settings["layout"] == "wild6d"
    lines = [json.loads(line) for line in (wild6d_run / "poses.jsonl").read_text().splitlines()]
    assert [line["frame"] for line in lines] == ["bottle/0001/1/0", "bottle/0001/1/1", "mug/0042/2/0",
                                                 "mug/0042/2/3"]
    for line in lines:
        assert line["status"] == "ok", line["error"]
        assert [o["category"] for o in line["objects"]] == [line["frame"].split("/")[0]]
    records = read_results(wild6d_run)
    assert [r["pred_class_ids"].tolist() for r in records] == [[NOCS.class_id("bottle")]] * 2 + \
        [[NOCS.class_id("mug")]] * 2
    assert [r["gt_class_ids"].tolist() for r in records] == [r["pred_class_ids"].tolist() for r in records]


def test_wild6d_protocol_scores_the_run_over_its_five_classes(wild6d_run, tmp_path, capsys):
    table, printed = evaluate_json(wild6d_run, "wild6d", tmp_path / "table.json", capsys)
    assert table["protocol"] == "wild6d"
    assert list(table["per_class"]) == list(WILD6D_CATEGORIES)
    assert list(table["mean"]) == WILD6D_COLUMNS
    header = next(line for line in printed.splitlines() if line.startswith("| class |"))
    assert header == "| class | IoU50 | 5°2cm | 5°5cm | 10°2cm | 10°5cm |"
    for name in ("bottle", "mug"):
        assert all(v is not None and 0.0 <= v <= 100.0 for v in table["per_class"][name].values())
    for name in ("bowl", "camera", "laptop"):  # no ground truth: 0 (counted in the mean over five)
        assert all(v == 0.0 for v in table["per_class"][name].values())
    perfect = tmp_path / "perfect.pkl"
    with open(perfect, "wb") as handle:
        pickle.dump(gt_as_predictions(read_results(wild6d_run)), handle)
    table, _ = evaluate_json(perfect, "wild6d", tmp_path / "perfect.json", capsys)
    for name in ("bottle", "mug"):
        assert all(v == pytest.approx(100.0) for v in table["per_class"][name].values()), name
    assert all(v == pytest.approx(40.0) for v in table["mean"].values())


@pytest.mark.slow
def test_wild6d_frames_with_a_housecat6d_model_are_refused(wild6d_root, housecat6d_pipeline, tmp_path, capsys):
    # bottle is a housecat6d class too, but numbered 2 there (NOCS: 1); mug is none of its classes
    out = tmp_path / "out"
    message = one_line_refusal(["--model", str(housecat6d_pipeline["model"]), "--images", str(wild6d_root),
                                "--out", str(out), "--no-progress"], capsys)
    assert "['bottle', 'mug']" in message and HOUSECAT6D.label in message and NOCS.label in message
    assert not out.exists()


def test_explicit_layout_on_another_folder_is_one_line(housecat6d_root, tiny_model_dir, tmp_path, capsys):
    message = one_line_refusal(["--model", str(tiny_model_dir), "--images", str(housecat6d_root), "--layout",
                                "wild6d", "--out", str(tmp_path / "out"), "--no-progress"], capsys)
    assert "no Wild6D class folder" in message
