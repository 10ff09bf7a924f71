"""mempose-export only ever replaces its own model directories, and an interrupted export leaves none half-made.

Real checkpoints, real exports, real subprocesses and real signals; refusals are checked to change nothing.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from fsguard import assert_unchanged, snapshot

from mempose.export.cli import main as export_main
from mempose.export.exporter import export_model
from mempose.export.staging import (
    PREVIOUS_MODEL,
    STAGED_MODEL,
    STAGING_MARKER,
    make_staging_dir,
    remove_stale_staging,
    staging_prefix,
)
from mempose.model.config import get_preset
from mempose.model.network import MemPose
from mempose.runtime.manifest import ManifestError, load_manifest

EXPORT_CLI = [sys.executable, "-m", "mempose.export.cli"]
STARTUP_TIMEOUT_S = 180  # a fresh Python importing torch on 2 busy cores


def save_tiny(path: Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    MemPose(get_preset("tiny")).save_checkpoint(path)
    return path


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    return save_tiny(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


@pytest.fixture(scope="module")
def old_model(tiny_ckpt, tmp_path_factory) -> Path:
    """A model directory from an earlier export (seed 0), copied where a test needs one."""
    out = tmp_path_factory.mktemp("old") / "model"
    return export_model(tiny_ckpt, out, verify=False, log=lambda _: None).out_dir


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("mempose-export: ")
    return lines[0]


def staging_dirs(target: Path) -> list[Path]:
    return sorted(p for p in target.parent.iterdir() if p.name.startswith(staging_prefix(target)))


def test_user_files_in_the_output_dir_survive(tiny_ckpt, tmp_path, capsys):
    data = tmp_path / "data"
    (data / "sub").mkdir(parents=True)
    (data / "notes.txt").write_text("mine")
    (data / "sub" / "frame.png").write_bytes(b"\x89PNG")
    before = snapshot(tmp_path)
    for extra in ([], ["--overwrite"]):
        assert export_main([str(tiny_ckpt), "-o", str(data), "--no-verify", *extra]) == 2
        assert "not a mempose model directory" in one_line(capsys.readouterr().err)
    assert_unchanged(before, tmp_path)


@pytest.mark.parametrize("out", [".", ".."])
def test_output_holding_the_checkpoint_is_refused(tmp_path, monkeypatch, capsys, out):
    work = tmp_path / "a" / "b"
    save_tiny(work / "tiny.pt")
    (work / "other.txt").write_text("mine")
    monkeypatch.chdir(work)
    before = snapshot(tmp_path)
    assert export_main(["tiny.pt", "-o", out, "--no-verify", "--overwrite"]) == 2
    assert "the checkpoint tiny.pt lies there" in one_line(capsys.readouterr().err)
    assert_unchanged(before, tmp_path)


def test_checkpoint_reached_through_a_symlink_counts_as_inside(tmp_path, capsys):
    model_dir = tmp_path / "out"
    save_tiny(model_dir / "tiny.pt")
    (tmp_path / "link.pt").symlink_to(model_dir / "tiny.pt")
    before = snapshot(tmp_path)
    assert export_main([str(tmp_path / "link.pt"), "-o", str(model_dir), "--no-verify"]) == 2
    assert "lies there" in one_line(capsys.readouterr().err)
    assert_unchanged(before, tmp_path)


def test_default_output_colliding_with_a_folder_is_refused(tmp_path, capsys):
    runs = tmp_path / "runs"
    save_tiny(runs / "x.pt")
    (runs / "x").mkdir()
    (runs / "x" / "000000_color.png").write_bytes(b"\x89PNG")  # a dataset folder that happens to be named x/
    before = snapshot(tmp_path)
    assert export_main([str(runs / "x.pt"), "--no-verify"]) == 2
    assert "x: is a non-empty directory and not a mempose model directory" in one_line(capsys.readouterr().err)
    assert_unchanged(before, tmp_path)


def test_file_or_link_as_output_is_refused(tiny_ckpt, tmp_path, capsys):
    (tmp_path / "file").write_text("mine")
    (tmp_path / "folder").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "folder")
    before = snapshot(tmp_path)
    assert export_main([str(tiny_ckpt), "-o", str(tmp_path / "file"), "--no-verify"]) == 2
    assert "exists and is not a directory" in one_line(capsys.readouterr().err)
    assert export_main([str(tiny_ckpt), "-o", str(tmp_path / "link"), "--no-verify"]) == 2
    assert "is a symbolic link" in one_line(capsys.readouterr().err)
    assert export_main([str(tiny_ckpt), "-o", str(tmp_path / "file" / "model"), "--no-verify"]) == 2
    assert "cannot create a directory there" in one_line(capsys.readouterr().err)
    assert_unchanged(before, tmp_path)


def test_model_dir_without_overwrite_is_refused(tiny_ckpt, old_model, tmp_path, capsys):
    target = tmp_path / "model"
    shutil.copytree(old_model, target)
    before = snapshot(tmp_path)
    assert export_main([str(tiny_ckpt), "-o", str(target), "--no-verify"]) == 2
    assert "a mempose model directory exists there; pass --overwrite" in one_line(capsys.readouterr().err)
    assert_unchanged(before, tmp_path)


def test_model_dir_holding_foreign_files_is_not_replaced(tiny_ckpt, old_model, tmp_path, capsys):
    target = tmp_path / "model"
    shutil.copytree(old_model, target)
    (target / "my_notes.txt").write_text("mine")
    before = snapshot(tmp_path)
    assert export_main([str(tiny_ckpt), "-o", str(target), "--no-verify", "--overwrite"]) == 2
    assert "my_notes.txt" in one_line(capsys.readouterr().err)
    assert_unchanged(before, tmp_path)


def test_overwrite_replaces_a_model_dir(old_model, tmp_path, capsys):
    target = tmp_path / "model"
    shutil.copytree(old_model, target)
    # an earlier export's extra file (as --int8 leaves encoder.int8.onnx), listed in its manifest
    old_manifest = json.loads((target / "manifest.json").read_text())
    old_encoder = old_manifest["files"]["encoder.onnx"]["sha256"]
    (target / "encoder.int8.onnx").write_bytes(b"old")
    old_manifest["files"]["encoder.int8.onnx"] = {"sha256": "0" * 64, "bytes": 3}
    (target / "manifest.json").write_text(json.dumps(old_manifest))
    second = save_tiny(tmp_path / "second.pt", seed=1)
    handlers_before = [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)]
    assert export_main([str(second), "-o", str(target), "--no-verify", "--overwrite"]) == 0
    assert [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)] == handlers_before  # ours are gone
    assert not (target / "encoder.int8.onnx").exists()
    manifest = load_manifest(target, allow_unverified=True).data
    assert manifest["status"] == "complete" and manifest["verification"] is None
    assert manifest["source_checkpoint"] == "second.pt"
    assert manifest["files"]["encoder.onnx"]["sha256"] != old_encoder
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model", "second.pt"]  # no staging or old copy left
    with pytest.raises(ManifestError, match="not verified"):  # --no-verify: mempose-run needs --allow-unverified
        load_manifest(target)


def test_empty_dir_is_used(tiny_ckpt, tmp_path):
    target = tmp_path / "empty"
    target.mkdir()
    report = export_model(tiny_ckpt, target, verify=False, log=lambda _: None)
    assert report.out_dir == target.resolve()
    assert load_manifest(target, allow_unverified=True).data["status"] == "complete"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]


def start_export(ckpt: Path, target: Path, *extra: str) -> subprocess.Popen:
    # SIGINT as a terminal delivers it: a suite started in the background by a shell inherits SIGINT
    # ignored, which the export rightly keeps ignored (InterruptGuard), and the test would measure that.
    return subprocess.Popen([*EXPORT_CLI, str(ckpt), "-o", str(target), "--overwrite", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def wait_for(condition, proc: subprocess.Popen, what: str) -> None:
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while not condition():
        if proc.poll() is not None:
            pytest.fail(f"the export ended (exit {proc.returncode}) before {what}: {proc.stderr.read()}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"no {what} after {STARTUP_TIMEOUT_S} s")
        time.sleep(0.005)


@pytest.mark.parametrize("signum, exit_code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_during_export_removes_staging_and_keeps_the_old_model(tiny_ckpt, old_model, tmp_path, signum,
                                                                      exit_code):
    target = tmp_path / "model"
    shutil.copytree(old_model, target)
    before = snapshot(tmp_path)
    proc = start_export(tiny_ckpt, target, "--no-verify")
    wait_for(lambda: staging_dirs(target), proc, "staging directory")
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == exit_code, err
    assert staging_dirs(target) == []
    assert_unchanged(before, tmp_path)  # the old model, byte for byte, and nothing else


def test_sigkilled_staging_is_not_loadable_and_the_next_export_removes_it(tiny_ckpt, old_model, tmp_path):
    target = tmp_path / "model"
    shutil.copytree(old_model, target)
    decoy = tmp_path / f"{staging_prefix(target)}decoy"  # our prefix but no marker: not ours
    decoy.mkdir()
    (decoy / "data.bin").write_bytes(b"mine")
    old_and_decoy = {name: snapshot(tmp_path / name) for name in ("model", decoy.name)}
    proc = start_export(tiny_ckpt, target, "--verify-frames", "1")
    # the staged manifest is written before the verification, which takes seconds: kill during it
    staged_manifest = lambda: [s for s in staging_dirs(target) if (s / STAGED_MODEL / "manifest.json").exists()]
    wait_for(staged_manifest, proc, "staged manifest")
    proc.kill()
    proc.communicate(timeout=60)
    (staging,) = [s for s in staging_dirs(target) if s != decoy]
    with pytest.raises(ManifestError, match="no manifest.json"):
        load_manifest(staging)
    with pytest.raises(ManifestError, match="status 'staging'"):
        load_manifest(staging / STAGED_MODEL, allow_unverified=True)
    for name, before in old_and_decoy.items():
        assert_unchanged(before, tmp_path / name)
    lines: list[str] = []
    export_model(tiny_ckpt, target, verify=False, overwrite=True, log=lines.append)
    assert not staging.exists() and any("left by an interrupted export" in line for line in lines)
    assert staging_dirs(target) == [decoy]
    assert_unchanged(old_and_decoy[decoy.name], decoy)
    assert load_manifest(target, allow_unverified=True).data["status"] == "complete"


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def set_marker_pid(staging: Path, pid: int) -> None:
    marker = json.loads((staging / STAGING_MARKER).read_text())
    (staging / STAGING_MARKER).write_text(json.dumps({**marker, "pid": pid}))


def test_stale_half_swap_gets_the_previous_model_back_and_live_staging_is_kept(old_model, tmp_path):
    target = tmp_path / "model"
    # a SIGKILL between the swap's two renames: the old model in staging/previous, the target name free
    half_swapped = make_staging_dir(target)
    shutil.copytree(old_model, half_swapped / PREVIOUS_MODEL)
    set_marker_pid(half_swapped, dead_pid())
    old = snapshot(half_swapped / PREVIOUS_MODEL)
    live = make_staging_dir(target)  # this process's: a running export
    (live / STAGED_MODEL / "encoder.onnx").write_bytes(b"in progress")
    live_before = snapshot(live)
    remove_stale_staging(target, log=lambda _: None)
    assert not half_swapped.exists()
    assert_unchanged(old, target)
    assert_unchanged(live_before, live)
    assert staging_dirs(target) == [live]


def test_hostile_checkpoint_is_refused_unrun_in_one_line(tmp_path):
    payload_ran = tmp_path / "payload_ran"

    class Hostile:
        def __reduce__(self):
            return (os.system, (f"touch {payload_ran}",))

    ckpt = tmp_path / "hostile.pt"
    torch.save({"format": "mempose-checkpoint", "format_version": 1, "state_dict": Hostile()}, ckpt)
    before = snapshot(tmp_path)
    result = subprocess.run([*EXPORT_CLI, str(ckpt), "-o", str(tmp_path / "out"), "--no-verify"],
                            capture_output=True, text=True, timeout=STARTUP_TIMEOUT_S)
    assert result.returncode == 2
    line = one_line(result.stderr)
    assert str(ckpt) in line and "refused, not loaded" in line and "system" in line
    assert "weights_only" not in line
    assert not payload_ran.exists()
    assert_unchanged(before, tmp_path)
