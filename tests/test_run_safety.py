"""mempose-run's safety: usage errors before any work, the OUT lock, --overwrite, signals, error.log,
non-finite poses, unverified models, the pixel cap and bounded memory on a crowded frame.

Real files, real onnxruntime sessions and, where concurrency or signals are the point, real
``mempose-run`` subprocesses and real signals.
"""
from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from fsguard import assert_unchanged, snapshot
from test_run import make_simple_layout

from mempose.memory_bank import MemoryBank
from mempose.runtime.cli import main as run_main
from mempose.runtime.manifest import write_manifest

RUN_COMMAND = [sys.executable, "-m", "mempose.runtime.cli"]
CHILD_TIMEOUT_S = 300


# ------------------------------------------------------------------------------------------ helpers
def six_frames(tmp_path_factory) -> Path:
    """Six rendered NOCS-layout frames, built once per test session (shared with test_run_resume.py)."""
    root = tmp_path_factory.getbasetemp() / "mempose_run_six_frames"
    if not (root / "test_list.txt").is_file():
        from mempose.data.synth import main as synth_main

        assert synth_main(["--out", str(root), "--frames", "6", "--seed", "5", "--split", "test",
                           "--frames-per-scene", "3", "--no-progress"]) == 0
    return root


def run_args(model: Path, images: Path, out: Path, *extra: str) -> list[str]:
    return ["--images", str(images), "--model", str(model), "--out", str(out), "--no-progress", *extra]


def start_run(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(RUN_COMMAND + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def run_child(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(RUN_COMMAND + args, capture_output=True, text=True, timeout=CHILD_TIMEOUT_S)


def complete_lines(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def wait_for_lines(path: Path, count: int, child: subprocess.Popen, timeout: float = CHILD_TIMEOUT_S) -> int:
    """Poll ``path`` until it holds ``count`` complete lines (the child must still be running)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        lines = complete_lines(path)
        if lines >= count:
            return lines
        if child.poll() is not None:
            raise AssertionError(f"mempose-run ended ({child.returncode}) before {count} lines: "
                                 f"{child.stderr.read()}")
        time.sleep(0.005)
    raise AssertionError(f"no {count} lines in {path} after {timeout} s")


def _refuse_constant(token: str) -> None:
    raise AssertionError(f"{token} in what must be strict JSON")


def strict_json_lines(path: Path) -> list[dict]:
    return [json.loads(line, parse_constant=_refuse_constant) for line in path.read_text().splitlines()]


def strict_json_file(path: Path) -> dict:
    return json.loads(path.read_text(), parse_constant=_refuse_constant)


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("mempose-run: "), lines
    return lines[0]


def tampered_model(source: Path, target: Path, **manifest_changes) -> Path:
    """A copy of ``source`` whose manifest fields are changed and whose files are re-hashed."""
    shutil.copytree(source, target)
    data = json.loads((target / "manifest.json").read_text())
    data.update(manifest_changes)
    write_manifest(target, data)
    return target


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    return six_frames(tmp_path_factory)


# ------------------------------------------------------------------------ usage errors before work
def _segmentation_folder(ctx: dict, pickles: dict[str, object]) -> Path:
    seg = ctx["tmp"] / "seg"
    seg.mkdir()
    for name, content in pickles.items():
        (seg / name).write_bytes(pickle.dumps(content))
    return seg


def _simple_layout_with(ctx: dict, file_name: str, text: str) -> list[str]:
    stem = (ctx["frames"] / "test_list.txt").read_text().split()[0]
    capture = ctx["tmp"] / "capture"
    make_simple_layout(ctx["frames"], capture, stem)
    (capture / file_name).write_text(text)
    return ["--images", str(capture)]


def case_out_is_a_file(ctx):
    ctx["out"].write_text("mine")
    return [], "exists and is not a folder"


def case_out_holds_outputs(ctx):
    ctx["out"].mkdir()
    (ctx["out"] / "poses.jsonl").write_text('{"frame": "x"}\n')
    return [], "holds outputs of an earlier run"


def case_summary_is_a_folder(ctx):
    (ctx["out"] / "summary.json").mkdir(parents=True)
    return ["--overwrite"], "not a regular file"


def case_save_memory_to_a_folder(ctx):
    (ctx["tmp"] / "banks").mkdir()
    return ["--update-memory", "--save-memory", str(ctx["tmp"] / "banks")], "is a folder"


def case_save_memory_onto_a_file(ctx, overwrite=False):
    existing = ctx["tmp"] / "bank.npz"
    existing.write_bytes(b"the user's own file")
    if overwrite:
        return ["--update-memory", "--save-memory", str(existing), "--overwrite"], "not a memory bank file"
    return ["--update-memory", "--save-memory", str(existing)], "exists; pass --overwrite"


def case_segmentation_not_a_dict(ctx):
    return ["--segmentation", str(_segmentation_folder(ctx, {"results_a.pkl": [1, 2, 3]}))], "must be a dict, got list"


def case_segmentation_twice_one_image(ctx):
    same = {"image_path": "data/test/scene_1/0000", "pred_class_ids": [1]}
    return ["--segmentation", str(_segmentation_folder(ctx, {"results_a.pkl": same, "results_b.pkl": same}))], \
        "also in"


def case_malformed_camera_json(ctx):
    return _simple_layout_with(ctx, "camera.json", '{"fx": 600, "fy": 600, "cx": 320}'), "camera.json: lacks cy"


def case_malformed_labels_json(ctx):
    return _simple_layout_with(ctx, "labels.json", '["mug"]'), "labels.json: labels must be a JSON object"


USAGE_CASES = {
    "intrinsics all zero": lambda ctx: (["--intrinsics", "0,0,0,0"], "focal lengths must be positive"),
    "intrinsics nan": lambda ctx: (["--intrinsics", "nan,590,320,240"], "must be a finite number"),
    "intrinsics three numbers": lambda ctx: (["--intrinsics", "1,2,3"], "four numbers"),
    "seed negative": lambda ctx: (["--seed", "-1"], "--seed must be a non-negative integer"),
    "seed not a number": lambda ctx: (["--seed", "abc"], "invalid int value"),
    "threads negative": lambda ctx: (["--threads", "-3"], "a thread count must be a whole number of at least 1"),
    "max-batch zero": lambda ctx: (["--max-batch", "0"], "--max-batch must be at least 1"),
    "max-pixels zero": lambda ctx: (["--max-pixels", "0"], "--max-pixels must be at least 1"),
    "pose solver unknown": lambda ctx: (["--pose-solver", "ransac"], "invalid choice: 'ransac'"),
    "overwrite and resume": lambda ctx: (["--overwrite", "--resume"], "not allowed with argument"),
    "unknown option": lambda ctx: (["--frobnicate"], "unrecognized arguments"),
    "simple layout on a NOCS folder": lambda ctx: (["--layout", "simple"], "missing colour folder"),
    "resume with nothing to resume": lambda ctx: (["--resume"], "nothing to continue"),
    "save-memory in a missing folder": lambda ctx: (["--save-memory", str(ctx["tmp"] / "no" / "bank.npz")],
                                                    "does not exist"),
    "out is a file": case_out_is_a_file,
    "out holds outputs": case_out_holds_outputs,
    "summary.json is a folder": case_summary_is_a_folder,
    "save-memory to a folder": case_save_memory_to_a_folder,
    "save-memory onto an existing file": case_save_memory_onto_a_file,
    "save-memory onto a user file with overwrite": lambda ctx: case_save_memory_onto_a_file(ctx, overwrite=True),
    "segmentation pickle that is no dict": case_segmentation_not_a_dict,
    "segmentation pickles of one image": case_segmentation_twice_one_image,
    "malformed camera.json": case_malformed_camera_json,
    "malformed labels.json": case_malformed_labels_json,
}


@pytest.mark.parametrize("case", sorted(USAGE_CASES))
def test_usage_error_is_one_line_before_any_work(case, frames, tmp_path, capsys):
    # The model directory does not exist: each refusal must come before the model is even looked at.
    ctx = {"tmp": tmp_path, "frames": frames, "out": tmp_path / "out"}
    extra, reason = USAGE_CASES[case](ctx)
    args = run_args(tmp_path / "no_model", frames, ctx["out"]) + extra  # a later --images wins
    before = snapshot(tmp_path)
    assert run_main(args) == 2
    line = one_line(capsys.readouterr().err)
    assert reason in line and "no_model" not in line
    assert_unchanged(before, tmp_path)


def test_a_bad_model_directory_creates_no_out(frames, tmp_path, capsys):
    before = snapshot(tmp_path)
    assert run_main(run_args(tmp_path / "no_model", frames, tmp_path / "out")) == 2
    assert "no_model" in one_line(capsys.readouterr().err)
    assert_unchanged(before, tmp_path)


def test_save_memory_onto_the_model_bank_is_refused(tiny_model_dir, frames, tmp_path, capsys):
    before = snapshot(tmp_path)
    bank = tiny_model_dir / "memory_bank.npz"
    bank_before = bank.read_bytes()
    code = run_main(run_args(tiny_model_dir, frames, tmp_path / "out", "--update-memory", "--overwrite",
                             "--save-memory", str(bank)))
    assert code == 2 and "model's own memory_bank.npz" in one_line(capsys.readouterr().err)
    assert bank.read_bytes() == bank_before
    assert_unchanged(before, tmp_path)


# --------------------------------------------------------------------------------------- OUT lock
def test_a_second_run_into_the_same_out_is_refused_naming_the_first(tiny_model_dir, frames, tmp_path):
    out = tmp_path / "out"
    first = start_run(run_args(tiny_model_dir, frames, out))
    try:
        wait_for_lines(out / "poses.jsonl", 1, first)
        os.kill(first.pid, signal.SIGSTOP)  # holds the lock, mid-run, for as long as the test needs
        before = snapshot(out)
        for extra in ([], ["--overwrite"], ["--resume"]):
            second = run_child(run_args(tiny_model_dir, frames, out, *extra))
            assert second.returncode == 2, second.stderr
            line = one_line(second.stderr)
            assert f"is in use by mempose-run pid {first.pid} (started " in line, line
        assert_unchanged(before, out)
    finally:
        os.kill(first.pid, signal.SIGCONT)
    assert first.wait(timeout=CHILD_TIMEOUT_S) == 0
    records = strict_json_lines(out / "poses.jsonl")
    assert [r["frame"] for r in records] == (frames / "test_list.txt").read_text().split()
    assert json.loads((out / ".mempose-run.lock").read_text())["pid"] == first.pid


# ------------------------------------------------------------------------------------- --overwrite
def _one_frame_copy(frames: Path, target: Path) -> Path:
    shutil.copytree(frames, target)
    for stem in (target / "test_list.txt").read_text().split()[1:]:
        for path in (target / stem).parent.glob(f"{Path(stem).name}_*"):
            path.unlink()
    return target


def test_overwrite_clears_every_tool_output_and_nothing_else(tiny_model_dir, frames, tmp_path):
    out = tmp_path / "out"
    assert run_main(run_args(tiny_model_dir, frames, out, "--vis", "--update-memory")) == 0
    assert len(list((out / "results").glob("results_*.pkl"))) == 6 and len(list((out / "vis").glob("*.png"))) == 6
    user_files = {out / "notes.txt": "mine", out / "results" / "my_table.csv": "a,b",
                  out / "vis" / "readme.md": "mine too", out / "vis" / "my_sketch.png": "not a frame's",
                  out / ".resume" / "mine": "x"}
    for path, text in user_files.items():
        path.write_text(text)
    (out / "results" / ".results_000009.pkl.abc_123.tmp").write_bytes(b"left by a killed run")

    one = _one_frame_copy(frames, tmp_path / "one")
    assert run_main(run_args(tiny_model_dir, one, out, "--vis", "--overwrite")) == 0
    assert len(strict_json_lines(out / "poses.jsonl")) == 1
    assert sorted(p.name for p in (out / "results").iterdir()) == ["my_table.csv", "results_000000.pkl"]
    assert sorted(p.name for p in (out / "vis").iterdir()) == ["my_sketch.png", "readme.md", "test__scene_1__0000.png"]
    assert not (out / ".resume" / "memory_state.npz").exists()  # frozen this time: no memory checkpoint
    assert strict_json_file(out / "summary.json")["frames"] == 1
    assert {p: p.read_text() for p in user_files} == user_files

    # A killed --overwrite run leaves no summary of the earlier run (it is deleted first).
    child = start_run(run_args(tiny_model_dir, frames, out, "--overwrite"))
    wait_for_lines(out / "poses.jsonl", 2, child)  # the earlier poses.jsonl had one line
    child.kill()
    assert child.wait(timeout=CHILD_TIMEOUT_S) == -signal.SIGKILL
    assert not (out / "summary.json").exists()
    assert {p: p.read_text() for p in user_files} == user_files


def test_an_out_with_only_user_files_is_fine(tiny_model_dir, frames, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert run_main(run_args(tiny_model_dir, _one_frame_copy(frames, tmp_path / "one"), out)) == 0
    assert (out / "notes.txt").read_text() == "mine"


# ----------------------------------------------------------------------------------------- signals
@pytest.mark.parametrize("signum, exit_code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_writes_summary_and_bank_then_resume_completes(signum, exit_code, tiny_model_dir, frames, tmp_path):
    out, bank_path = tmp_path / "out", tmp_path / "bank.npz"
    args = run_args(tiny_model_dir, frames, out, "--update-memory", "--save-memory", str(bank_path))
    child = start_run(args)
    wait_for_lines(out / "poses.jsonl", 1, child)
    os.kill(child.pid, signum)
    assert child.wait(timeout=CHILD_TIMEOUT_S) == exit_code
    assert f"interrupted ({signal.Signals(signum).name}) after" in child.stderr.read()
    summary = strict_json_file(out / "summary.json")
    records = strict_json_lines(out / "poses.jsonl")
    assert summary["interrupted"] is True and summary["frames"] == len(records) < 6
    # The saved bank is the memory after the last complete line: the resume checkpoint's.
    saved = MemoryBank.load(bank_path).state()
    with np.load(out / ".resume" / "memory_state.npz") as checkpoint:
        assert json.loads(str(checkpoint["metadata"][()]))["lines"] == len(records)
        assert all(np.array_equal(saved[key], checkpoint[key]) for key in ("bank", "fill", "fifo_ptr"))

    resumed = run_child(args + ["--resume"])
    assert resumed.returncode == 0, resumed.stderr
    summary = strict_json_file(out / "summary.json")
    assert summary["interrupted"] is False and summary["frames"] == 6 and summary["resumed_after_lines"] == len(records)
    assert len(strict_json_lines(out / "poses.jsonl")) == 6


# --------------------------------------------------------------------------------------- error.log
def test_an_unexpected_failure_goes_to_error_log_with_one_line(tiny_model_dir, frames, tmp_path):
    out = tmp_path / "out"
    child = start_run(run_args(tiny_model_dir, frames, out))
    wait_for_lines(out / "poses.jsonl", 1, child)
    (out / "summary.json").mkdir()  # the final atomic write of the summary will fail
    _, err = child.communicate(timeout=CHILD_TIMEOUT_S)
    assert child.returncode == 1
    line = one_line(err)
    assert "internal error (IsADirectoryError" in line and line.endswith(f"traceback in {out / 'error.log'}")
    log = (out / "error.log").read_text()
    assert "Traceback (most recent call last)" in log and "IsADirectoryError" in log
    assert len(strict_json_lines(out / "poses.jsonl")) == 6


def test_a_failed_save_memory_at_the_end_still_writes_the_summary(tiny_model_dir, frames, tmp_path):
    out, bank = tmp_path / "out", tmp_path / "bank.npz"
    child = start_run(run_args(tiny_model_dir, frames, out, "--update-memory", "--save-memory", str(bank)))
    wait_for_lines(out / "poses.jsonl", 1, child)
    bank.mkdir()  # the bank's final atomic write will fail
    _, err = child.communicate(timeout=CHILD_TIMEOUT_S)
    assert child.returncode == 1
    assert f"--save-memory {bank}: Is a directory" in one_line(err)
    summary = strict_json_file(out / "summary.json")
    assert summary["frames"] == 6 and summary["saved_memory"] is None and "Is a directory" in summary["save_memory_error"]


# ------------------------------------------------------------------------------------- wrong results
def test_a_bank_of_huge_values_gives_object_errors_and_strict_json(tiny_model_dir, frames, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(tiny_model_dir, model)
    bank = MemoryBank.load(model / "memory_bank.npz")
    state = bank.state()
    huge = MemoryBank(np.full(bank.shape, 3e38, np.float32), state["fill"], state["fifo_ptr"],
                      strategy=bank.strategy, gumbel_scale=bank.gumbel_scale, topk=bank.topk,
                      categories=bank.categories)
    huge.save(model / "memory_bank.npz")  # a valid bank file: its checksum is recomputed
    write_manifest(model, json.loads((model / "manifest.json").read_text()))  # and so are the manifest's hashes
    out = tmp_path / "out"
    assert run_main(run_args(model, frames, out)) == 1
    records = strict_json_lines(out / "poses.jsonl")  # no NaN / Infinity token anywhere
    objects = [o for r in records for o in r["objects"]]
    assert objects and all(o["status"] == "error" and o["error"].startswith("non-finite pose") for o in objects)
    assert all("t" not in o for o in objects)
    assert all(r["status"] == "error" and "non-finite pose" in r["error"] for r in records)
    summary = strict_json_file(out / "summary.json")
    assert summary["objects_failed"] == summary["objects"] == len(objects)
    for path in (out / "results").glob("results_*.pkl"):
        with open(path, "rb") as handle:
            assert len(pickle.load(handle)["pred_RTs"]) == 0  # no non-finite pose reaches the evaluation


def test_unverified_model_needs_allow_unverified_and_summary_says_so(tiny_model_dir, frames, tmp_path, capsys):
    one = _one_frame_copy(frames, tmp_path / "one")
    unverified = tampered_model(tiny_model_dir, tmp_path / "unverified", verification=None)
    failed = tampered_model(tiny_model_dir, tmp_path / "failed", verification={
        "passed": False, "tolerance": 1e-4, "max_abs_diff": {"frozen/rotation": 0.5}})
    for model, status in ((unverified, "not verified"), (failed, "failed")):
        out = tmp_path / f"out_{model.name}"
        before = snapshot(tmp_path)
        assert run_main(run_args(model, one, out)) == 2
        assert "--allow-unverified" in one_line(capsys.readouterr().err)
        assert_unchanged(before, tmp_path)
        assert run_main(run_args(model, one, out, "--allow-unverified")) == 0
        summary = strict_json_file(out / "summary.json")
        assert summary["verification"] == status and summary["allow_unverified"] is True
    out = tmp_path / "out_verified"
    assert run_main(run_args(tiny_model_dir, one, out)) == 0
    summary = strict_json_file(out / "summary.json")
    assert summary["verification"] == "passed" and summary["allow_unverified"] is False


def test_max_pixels_refuses_larger_frames_from_their_header(tiny_model_dir, frames, tmp_path):
    one = _one_frame_copy(frames, tmp_path / "one")
    out = tmp_path / "out"
    assert run_main(run_args(tiny_model_dir, one, out, "--max-pixels", str(640 * 480 - 1))) == 1
    (record,) = strict_json_lines(out / "poses.jsonl")
    assert record["status"] == "error" and "max_pixels" in record["error"]
    assert run_main(run_args(tiny_model_dir, one, out, "--overwrite", "--max-pixels", str(640 * 480))) == 0


# ---------------------------------------------------------------------------- a frame of 300 objects
CROWD_OBJECTS = 300
# Peak RSS of mempose-run on that frame with the tiny model, measured here (2 cores, onnxruntime 1.32):
# --max-batch 8 (the default, session.DEFAULT_MAX_BATCH): 1.15 GB, 16: 1.35 GB, 32: 1.75 GB, 64: 2.54 GB, all 300
# at once: 5.06 GB.
CROWD_RSS_BOUND_MB = 2000


def crowded_frame(root: Path, objects: int = CROWD_OBJECTS) -> Path:
    """A simple-layout frame (real PNGs) with ``objects`` labelled 14x14 blobs in front of a tilted plane."""
    for sub in ("color", "depth", "masks"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    height, width, cell = 480, 640, 32
    columns = width // cell
    assert objects <= columns * (height // cell)
    rng = np.random.default_rng(0)
    cv2.imwrite(str(root / "color" / "000000.png"), rng.integers(0, 255, (height, width, 3), dtype=np.uint8))
    rows, cols = np.mgrid[0:height, 0:width]
    depth_mm = (800 + 0.2 * cols + 0.1 * rows).astype(np.uint16)
    mask = np.zeros((height, width), np.uint16)  # ids above 255
    for k in range(objects):
        top, left = (k // columns) * cell + 9, (k % columns) * cell + 9
        mask[top:top + 14, left:left + 14] = k + 1
        depth_mm[top:top + 14, left:left + 14] -= 30
    cv2.imwrite(str(root / "depth" / "000000.png"), depth_mm)
    cv2.imwrite(str(root / "masks" / "000000.png"), mask)
    names = ("bottle", "bowl", "camera", "can", "laptop", "mug")
    (root / "labels.json").write_text(json.dumps({str(k + 1): names[k % len(names)] for k in range(objects)}))
    (root / "camera.json").write_text(json.dumps({"fx": 591.0, "fy": 590.0, "cx": 322.5, "cy": 244.1,
                                                  "depth_scale": 0.001}))
    return root


def peak_rss_mb(args: list[str]) -> tuple[int, float]:
    """Exit status and peak RSS (MB) of one mempose-run, measured in a wrapper process of its own."""
    wrapper = ("import resource, subprocess, sys; "
               f"code = subprocess.run({RUN_COMMAND + args!r}).returncode; "
               "print(code, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
    done = subprocess.run([sys.executable, "-c", wrapper], capture_output=True, text=True, timeout=CHILD_TIMEOUT_S)
    code, kilobytes = done.stdout.split()[-2:]
    return int(code), int(kilobytes) / 1024


def test_a_frame_of_300_objects_runs_in_bounded_memory(tiny_model_dir, tmp_path):
    capture = crowded_frame(tmp_path / "crowd")
    out = tmp_path / "out"
    code, rss_mb = peak_rss_mb(run_args(tiny_model_dir, capture, out))
    assert code == 0
    (record,) = strict_json_lines(out / "poses.jsonl")
    assert len(record["objects"]) == CROWD_OBJECTS and all(o["status"] == "ok" for o in record["objects"])
    assert rss_mb < CROWD_RSS_BOUND_MB, f"peak RSS {rss_mb:.0f} MB"


# ------------------------------------------------------------------------------ the console script
def _cli_child(args: list[str]) -> subprocess.CompletedProcess:
    """``mempose-run``'s console-script function in a fresh process; prints the global pool's size last."""
    code = ("import sys; from mempose.runtime import cli, ort_env; "
            f"sys.argv = ['mempose-run', *{args!r}]; status = cli.cli(); "
            "print('pool', ort_env.global_pool_threads()); raise SystemExit(status)")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=CHILD_TIMEOUT_S)


def test_the_console_script_makes_the_global_pool_of_threads(tiny_model_dir, frames, tmp_path):
    one = _one_frame_copy(frames, tmp_path / "one")
    done = _cli_child(run_args(tiny_model_dir, one, tmp_path / "out", "--threads", "1"))
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[-1] == "pool 1"
    assert len(strict_json_lines(tmp_path / "out" / "poses.jsonl")) == 1
    done = _cli_child(run_args(tiny_model_dir, one, tmp_path / "out_default"))
    assert done.returncode == 0 and done.stdout.splitlines()[-1] == "pool 0"  # onnxruntime's default size
    for bad in ("0", "abc"):
        reason = "a thread count must be a whole number of at least 1"
        before = snapshot(tmp_path)
        done = _cli_child(run_args(tmp_path / "no_model", one, tmp_path / "out2", "--threads", bad))
        assert done.returncode == 2 and reason in one_line(done.stderr)
        assert done.stdout.splitlines()[-1] == "pool None"  # refused before any pool or session
        assert_unchanged(before, tmp_path)


def test_main_in_process_makes_no_global_pool(tiny_model_dir, frames, tmp_path):
    from mempose.runtime.ort_env import global_pool_threads

    one = _one_frame_copy(frames, tmp_path / "one")
    assert run_main(run_args(tiny_model_dir, one, tmp_path / "out", "--threads", "1")) == 0
    assert global_pool_threads() is None
