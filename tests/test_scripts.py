"""scripts/: the learning-curve plot and the ablation table, run as the README runs them, on the
committed training logs and mempose-eval results; the evaluation script on a real export and run."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

ROOT = Path(__file__).resolve().parents[1]
METRICS = sorted((ROOT / "models").glob("*heldout_*.metrics.json"))
LOGS = sorted((ROOT / "models").glob("*.train.log.jsonl"))


def script(name: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / name), *args], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)


def test_ablation_table_means_the_seeds_and_names_the_lowest_class():
    assert len(METRICS) >= 2, METRICS
    a, b = METRICS[:2]
    done = script("ablation_table.py", f"one={a}", f"two seeds={a},{b}")
    assert done.returncode == 0, done.stderr
    header, _, one, two = done.stdout.strip().splitlines()
    assert header.startswith("| memory | seeds | IoU25 |")
    ra, rb = (json.loads(p.read_text()) for p in (a, b))
    cells = [c.strip() for c in two.strip("|").split("|")]
    assert cells[:2] == ["two seeds", "2"]
    mean = (ra["mean"]["10deg5cm"] + rb["mean"]["10deg5cm"]) / 2
    low, high = sorted((ra["mean"]["10deg5cm"], rb["mean"]["10deg5cm"]))
    assert cells[8] == f"{mean:.1f} ({low:.1f}-{high:.1f})"
    recalls = sorted(r["pose_recall"]["mean"]["10deg5cm"] for r in (ra, rb))
    assert cells[9] == f"{sum(recalls) / 2:.1f} ({recalls[0]:.1f}-{recalls[1]:.1f})"
    old_result = next(p for p in METRICS if "pose_recall" not in json.loads(p.read_text()))
    done = script("ablation_table.py", f"old={old_result}")
    assert done.returncode == 0 and done.stdout.strip().splitlines()[-1].split("|")[10].strip() == "-"
    worst = min(ra["per_class"], key=lambda n: ra["per_class"][n]["10deg5cm"])
    assert one.rstrip(" |").endswith(f"{ra['per_class'][worst]['10deg5cm']:.1f} {worst}")


def test_ablation_table_adds_the_recall_of_named_classes():
    recorded = [p for p in METRICS if "pose_recall" in json.loads(p.read_text())]
    a, b = recorded[:2]
    done = script("ablation_table.py", f"m={a},{b}", "--class-recall", "camera,mug", "--first-column", "model")
    assert done.returncode == 0, done.stderr
    header, _, row = done.stdout.strip().splitlines()
    names = [c.strip() for c in header.strip("|").split("|")]
    assert names[0] == "model" and names[10:12] == ["camera recall 10deg5cm", "mug recall 10deg5cm"]
    cells = [c.strip() for c in row.strip("|").split("|")]
    for column, category in ((10, "camera"), (11, "mug")):
        values = sorted(json.loads(p.read_text())["pose_recall"]["per_class"][category]["10deg5cm"] for p in (a, b))
        assert cells[column] == f"{sum(values) / 2:.1f} ({values[0]:.1f}-{values[1]:.1f})"
    done = script("ablation_table.py", f"m={a}", "--class-recall", "no_such_class")
    assert done.returncode == 0 and [c.strip() for c in done.stdout.splitlines()[-1].split("|")][11] == "-"


def test_ablation_table_refuses_what_is_not_an_eval_result(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"mean": {"IoU25": float("nan")}, "per_class": {}}))
    for arg in (f"x={bad}", "no-equals-sign", f"x={tmp_path / 'missing.json'}"):
        done = script("ablation_table.py", arg)
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, (arg, done.stderr)
    done = script("ablation_table.py")  # argparse's own errors are one line too
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [
        "ablation_table.py: the following arguments are required: rows (see --help)"]


@pytest.mark.parametrize("log", LOGS[:1], ids=lambda p: p.name)
def test_learning_curve_is_a_png_and_is_never_written_over_unasked(tmp_path, log):
    out = tmp_path / "curve.png"
    done = script("plot_learning_curve.py", str(log), "-o", str(out))
    assert done.returncode == 0, done.stderr
    image = cv2.imread(str(out))
    assert image is not None and image.shape[0] > 200 and image.shape[1] > 200 and image.std() > 0
    before = out.read_bytes()
    again = script("plot_learning_curve.py", str(log), "-o", str(out))
    assert again.returncode == 2 and "exists; pass --overwrite" in again.stderr and out.read_bytes() == before
    assert script("plot_learning_curve.py", str(log), "-o", str(out), "--overwrite").returncode == 0


def evaluate(checkpoint: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    import os
    return subprocess.run(["bash", str(ROOT / "scripts" / "evaluate_next_model.sh"), checkpoint], capture_output=True,
                          text=True, timeout=600, cwd=ROOT, env={**os.environ, **env})


def test_evaluate_next_model_writes_both_memory_rows_and_refuses_a_missing_checkpoint(
        tmp_path, tiny_checkpoint, rendered_frames):
    env = {"EVAL_DIR": str(tmp_path / "eval"), "HELDOUT": str(rendered_frames)}
    done = evaluate(str(tiny_checkpoint), env)
    assert done.returncode == 0, done.stderr[-2000:]
    runs = ("frozen", "update", "frozen_umeyama", "update_umeyama")
    for run in runs:
        row = json.loads((tmp_path / "eval" / "tiny" / f"{run}.metrics.json").read_text())
        assert set(row["per_class"]) and "10deg5cm" in row["mean"]
    assert not (tmp_path / "eval" / "tiny" / "none.metrics.json").exists()
    objects = {run: [obj for line in (tmp_path / "eval" / "tiny" / f"run_{run}" / "poses.jsonl").open()
                     for obj in json.loads(line)["objects"]] for run in runs}
    rotations = {run: [obj["R"] for obj in found] for run, found in objects.items()}
    assert len(rotations["frozen"]) == len(rotations["update"]) > 0
    assert rotations["frozen"] != rotations["update"]  # the warm random memory is updated and read
    assert {obj["pose_from"] for obj in objects["frozen"]} == {"regression"}
    manifest = json.loads((tmp_path / "eval" / "tiny" / "model" / "manifest.json").read_text())
    assert manifest["pose_solver"] == {"name": "umeyama", "max_residual": 0.05}  # how the shipped model is exported
    summary = json.loads((tmp_path / "eval" / "tiny" / "run_frozen_umeyama" / "summary.json").read_text())
    assert summary["pose_solver"] == "umeyama"
    again = evaluate(str(tiny_checkpoint), env)  # a rerun replaces its own outputs
    assert again.returncode == 0, again.stderr[-2000:]
    missing = evaluate(str(tmp_path / "missing.pt"), env)
    assert missing.returncode == 2 and len(missing.stderr.strip().splitlines()) == 1

    # sampling_spread.sh: the same export on other point-sampling seeds, umeyama, frozen memory
    def spread(eval_dir: Path, seeds: str) -> subprocess.CompletedProcess:
        return subprocess.run(["bash", str(ROOT / "scripts" / "sampling_spread.sh"), str(eval_dir)],
                              capture_output=True, text=True, timeout=600, cwd=ROOT,
                              env={**os.environ, "HELDOUT": str(rendered_frames), "SEEDS": seeds})
    done = spread(tmp_path / "eval" / "tiny", "1 2")
    assert done.returncode == 0, done.stderr[-2000:]
    sampled = tmp_path / "eval" / "tiny" / "sampling"
    assert sorted(p.name for p in sampled.glob("*.metrics.json")) == ["s1.metrics.json", "s2.metrics.json"]
    seeded = [[obj["R"] for line in (sampled / f"run_s{seed}" / "poses.jsonl").open()
               for obj in json.loads(line)["objects"]] for seed in (1, 2)]
    assert len(seeded[0]) == len(rotations["frozen_umeyama"])
    assert seeded[0] != rotations["frozen_umeyama"] and seeded[0] != seeded[1]  # other point samples
    summary = json.loads((sampled / "run_s1" / "summary.json").read_text())
    assert summary["pose_solver"] == "umeyama"
    for eval_dir, seeds in ((tmp_path / "no-export", "1"), (tmp_path / "eval" / "tiny", "1 x")):
        refused = spread(eval_dir, seeds)
        assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1, refused.stderr
    assert not (tmp_path / "no-export").exists() and not (sampled / "run_sx").exists()


def test_next_model_data_refuses_an_unknown_part_before_writing_anything(tmp_path):
    (tmp_path / "scripts").mkdir()  # a copy of the script in an empty root: out/data must stay unwritten
    shutil.copy(ROOT / "scripts" / "next_model_data.sh", tmp_path / "scripts")
    (tmp_path / ".venv").symlink_to(ROOT / ".venv", target_is_directory=True)
    done = subprocess.run(["bash", str(tmp_path / "scripts" / "next_model_data.sh"), "heldout", "bogus"],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [
        "next_model_data.sh: unknown part 'bogus' (train, heldout, wide or val)"]
    assert not (tmp_path / "out").exists()



@pytest.mark.parametrize(("script", "source", "start", "held", "expected", "weights"), [
    ("train_third_cycle.sh", "tiny_next.pt", 4000, 4400, "holds 4400 iterations; the third cycle starts from 4000", ""),
    ("train_fourth_cycle.sh", "tiny_c3.pt", 6000, 6400, "holds 6400 iterations; the fourth cycle starts from 6000", ""),
    ("train_fifth_cycle.sh", "tiny_c4_nocs6.pt", 8000, 8400, "holds 8400 iterations; the fifth cycle starts from 8000",
     "nocs=6"),
])
def test_a_later_cycle_refuses_a_source_elsewhere_in_the_schedule_and_writes_nothing(tmp_path, script, source, start,
                                                                                      held, expected, weights):
    """A source trained past the cycle's start sits elsewhere in the schedule: refused (exit 2, one line) before
    any copy."""
    import torch

    from mempose.model.checkpoint import read_checkpoint

    payload = read_checkpoint(ROOT / "models" / source)
    assert payload["train_meta"]["iterations"] == start  # the committed source is at the cycle's start
    payload["train_meta"] = {**payload["train_meta"], "iterations": held}
    models = tmp_path / "models"
    models.mkdir()
    torch.save(payload, models / source)
    done = subprocess.run(["bash", str(ROOT / "scripts" / script)], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "OUT_DIR": str(models), "LOSS_WEIGHTS": weights,
                                            "HIDDEN_HANDLE": "symmetric" if script == "train_fifth_cycle.sh" else ""})
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [f"{script}: {models / source} {expected}"]
    assert sorted(p.name for p in models.iterdir()) == [source]


@pytest.mark.parametrize(("script", "variable", "value", "expected"), [
    ("train_fourth_cycle.sh", "LOSS_WEIGHTS", "nocs=6 rec=1/..",
     "train_fourth_cycle.sh: LOSS_WEIGHTS item 'rec=1/..' is not NAME=NUMBER"),
    ("train_third_cycle.sh", "LOSS_WEIGHTS", "nocs", "train_third_cycle.sh: LOSS_WEIGHTS item 'nocs' is not NAME=NUMBER"),
    ("train_next_model.sh", "LOSS_WEIGHTS", "nocs=6", "train_next_model.sh: LOSS_WEIGHTS changes a later cycle"),
    ("train_fifth_cycle.sh", "HIDDEN_HANDLE", "yes",
     "train_fifth_cycle.sh: HIDDEN_HANDLE is 'yes'; the only rule is 'symmetric'"),
    ("train_fourth_cycle.sh", "HIDDEN_HANDLE", "symmetric", "train_fourth_cycle.sh: HIDDEN_HANDLE changes the fifth cycle"),
    ("train_next_model.sh", "HIDDEN_HANDLE", "symmetric", "train_next_model.sh: HIDDEN_HANDLE changes the fifth cycle"),
    ("train_fifth_cycle.sh", "INSTANCE_WEIGHTS", "mug=3 mug=../x",
     "train_fifth_cycle.sh: INSTANCE_WEIGHTS item 'mug=../x' is not CLASS=NUMBER"),
    ("train_fourth_cycle.sh", "INSTANCE_WEIGHTS", "mug=3", "train_fourth_cycle.sh: INSTANCE_WEIGHTS changes the fifth cycle"),
])
def test_a_cycle_variant_is_checked_before_any_file_is_named_or_written(tmp_path, script, variable, value, expected):
    """LOSS_WEIGHTS, HIDDEN_HANDLE and INSTANCE_WEIGHTS name a later cycle's file, so a malformed value is refused
    before anything is copied; the first stage has the recipe's weights (a variant is a later cycle), and
    HIDDEN_HANDLE and INSTANCE_WEIGHTS name the fifth cycle's file (_hhsym, _iwmug3) and no earlier one."""
    models = tmp_path / "models"
    models.mkdir()
    done = subprocess.run(["bash", str(ROOT / "scripts" / script)], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "OUT_DIR": str(models), variable: value})
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1
    assert done.stderr.startswith(expected), done.stderr
    assert list(models.iterdir()) == []


def _rotation(axis: str, degrees: float):
    import numpy as np

    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # y


def test_rotation_errors_splits_tilt_and_yaw_per_class_and_handle_visibility(tmp_path):
    """Known rotations in a real results pickle: tilt and signed yaw come back per class, the yaw only where it
    is defined, each object paired with its own prediction (listed in another order), a missing one counted."""
    import pickle

    import numpy as np

    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    base = q * np.sign(np.linalg.det(q))  # some proper rotation as the true pose
    # (class id, handle visible, true translation, tilt, yaw): NOCS ids camera 3, bottle 1, mug 6
    objects = [(3, 1, (0.1, 0.0, 0.6), 5.0, 20.0), (3, 1, (-0.2, 0.1, 0.7), 2.0, -40.0),
               (1, 1, (0.0, -0.1, 0.5), 3.0, 90.0), (6, 1, (0.2, 0.2, 0.8), 4.0, -70.0),
               (6, 0, (-0.1, -0.2, 0.9), 6.0, 150.0), (6, 1, (0.3, -0.3, 1.0), 1.0, 5.0)]
    gt_rts, pred_rts = [], []
    for k, (_, _, t, tilt, yaw) in enumerate(objects):
        scale = 0.2 + 0.05 * k
        gt, pred = np.eye(4), np.eye(4)
        gt[:3, :3], gt[:3, 3] = scale * base, t
        pred[:3, :3] = 1.1 * scale * base @ _rotation("y", yaw) @ _rotation("x", tilt)
        pred[:3, 3] = np.asarray(t) + 0.01
        gt_rts.append(gt)
        pred_rts.append(pred)
    order = [4, 2, 0, 3, 1]  # the last mug has no prediction
    result = {"gt_class_ids": np.array([o[0] for o in objects], dtype=np.int32),
              "gt_RTs": np.array(gt_rts), "gt_scales": np.ones((6, 3)),
              "gt_handle_visibility": np.array([o[1] for o in objects], dtype=np.int32),
              "pred_class_ids": np.array([objects[i][0] for i in order], dtype=np.int32),
              "pred_scores": np.ones(5, dtype=np.float32), "pred_RTs": np.array([pred_rts[i] for i in order]),
              "pred_scales": np.ones((5, 3))}
    (tmp_path / "results").mkdir()
    with open(tmp_path / "results" / "0000.pkl", "wb") as handle:
        pickle.dump(result, handle)
    out = tmp_path / "table.json"
    done = script("rotation_errors.py", str(tmp_path / "results"), "--json", str(out))
    assert done.returncode == 0, done.stderr
    table = json.loads(out.read_text())
    assert set(table) == {"bottle", "camera", "mug (handle hidden)", "mug (handle visible)"}
    camera = table["camera"]
    assert camera["objects"] == 2 and camera["missing"] == 0
    assert camera["tilt_median"] == pytest.approx(3.5, abs=1e-6)  # the mean of 5 and 2
    assert camera["abs_yaw_median"] == pytest.approx(30.0, abs=1e-6)
    assert camera["yaw_within_10"] == 0 and camera["yaw_within_30"] == 50 and camera["yaw_within_60"] == 100
    assert camera["error_median"] > camera["abs_yaw_median"]  # the whole geodesic angle
    bottle = table["bottle"]  # yaw free: the error is the tilt, no yaw columns
    assert bottle["error_median"] == pytest.approx(3.0, abs=1e-6) and bottle["abs_yaw_median"] is None
    visible = table["mug (handle visible)"]
    assert visible["objects"] == 1 and visible["missing"] == 1
    assert visible["abs_yaw_median"] == pytest.approx(70.0, abs=1e-6) and visible["yaw_within_60"] == 0
    hidden = table["mug (handle hidden)"]
    assert hidden["error_median"] == pytest.approx(6.0, abs=1e-6) and hidden["abs_yaw_median"] is None
    assert "| camera | 2 | 0 |" in done.stdout

    again = script("rotation_errors.py", str(tmp_path / "results"), "--json", str(out))
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and "--overwrite" in again.stderr
    assert script("rotation_errors.py", str(tmp_path / "results"), "--json", str(out), "--overwrite").returncode == 0
    foreign = tmp_path / "notes.json"
    foreign.write_text('{"mine": 1}\n')
    refused = script("rotation_errors.py", str(tmp_path / "results"), "--json", str(foreign), "--overwrite")
    assert refused.returncode == 2 and "refusing" in refused.stderr and foreign.read_text() == '{"mine": 1}\n'
    missing = script("rotation_errors.py", str(tmp_path / "nothing"))
    assert missing.returncode == 2 and missing.stderr.count("\n") == 1


def test_choose_pose_solver_compares_the_solvers_on_one_set_of_graph_outputs(rendered_frames, tmp_path):
    from mempose.export.exporter import export_model

    shipped = tmp_path / "shipped"  # the trained model: a random one is within no threshold either way
    export_model(ROOT / "models" / "tiny.pt", shipped, verify_frames=1, log=lambda _: None)
    done = script("choose_pose_solver.py", str(shipped), str(rendered_frames), "--limits", "0,1e9")
    assert done.returncode == 0, done.stderr
    rows = {line.split("|")[1].strip(): line.split("|")[2:-1] for line in done.stdout.splitlines()
            if line.startswith("| ") and not line.startswith("| solver")}
    assert list(rows) == ["regression", "umeyama 0", "umeyama 1e+09", "umeyama, every fit"]
    assert rows["umeyama 0"] == rows["regression"]  # a limit of 0 admits no fit
    assert rows["umeyama 1e+09"] == rows["umeyama, every fit"]
    assert rows["regression"] != rows["umeyama, every fit"]
    for args, message in ((["--limits", "0.05,x"], "comma-separated numbers"), (["--limits", "-1"], ">= 0")):
        bad = script("choose_pose_solver.py", str(shipped), str(rendered_frames), *args)
        assert bad.returncode == 2 and message in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    missing = script("choose_pose_solver.py", str(shipped), str(tmp_path / "none"))
    assert missing.returncode == 2 and "not a folder" in missing.stderr
