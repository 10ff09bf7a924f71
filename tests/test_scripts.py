"""scripts/: the learning-curve plot and the ablation table, run as the README runs them, on the
committed training logs and mempose-eval results; the evaluation script on a real export and run."""
from __future__ import annotations

import json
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
    worst = min(ra["per_class"], key=lambda n: ra["per_class"][n]["10deg5cm"])
    assert one.rstrip(" |").endswith(f"{ra['per_class'][worst]['10deg5cm']:.1f} {worst}")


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
    rows = {}
    for mode in ("frozen", "update"):
        rows[mode] = json.loads((tmp_path / "eval" / "tiny" / f"{mode}.metrics.json").read_text())
        assert set(rows[mode]["per_class"]) and "10deg5cm" in rows[mode]["mean"]
    assert not (tmp_path / "eval" / "tiny" / "none.metrics.json").exists()
    rotations = {mode: [obj["R"] for line in (tmp_path / "eval" / "tiny" / f"run_{mode}" / "poses.jsonl").open()
                        for obj in json.loads(line)["objects"]] for mode in ("frozen", "update")}
    assert len(rotations["frozen"]) == len(rotations["update"]) > 0
    assert rotations["frozen"] != rotations["update"]  # the warm random memory is updated and read
    again = evaluate(str(tiny_checkpoint), env)  # a rerun replaces its own outputs
    assert again.returncode == 0, again.stderr[-2000:]
    missing = evaluate(str(tmp_path / "missing.pt"), env)
    assert missing.returncode == 2 and len(missing.stderr.strip().splitlines()) == 1


def test_next_model_data_refuses_an_unknown_part_before_writing_anything(tmp_path):
    (tmp_path / "scripts").mkdir()  # a copy of the script in an empty root: out/data must stay unwritten
    shutil.copy(ROOT / "scripts" / "next_model_data.sh", tmp_path / "scripts")
    (tmp_path / ".venv").symlink_to(ROOT / ".venv", target_is_directory=True)
    done = subprocess.run(["bash", str(tmp_path / "scripts" / "next_model_data.sh"), "heldout", "bogus"],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [
        "next_model_data.sh: unknown part 'bogus' (train, heldout or wide)"]
    assert not (tmp_path / "out").exists()
