"""mempose-train and mempose-init never replace a checkpoint or log unasked, refuse bad settings before any
work, refuse hostile checkpoints unrun, and clean the temporary files of a killed checkpoint save.

Real synthetic data, real trainings, real subprocesses and signals; refusals are checked to change nothing.
"""
from __future__ import annotations

import os
import shutil
import signal
from pathlib import Path

import pytest
import torch
from fsguard import assert_unchanged, snapshot, start_stuck_atomic_writer

from mempose.data.synth import main as synth_main
from mempose.model.checkpoint import atomic_torch_save, read_checkpoint
from mempose.model.cli import main as init_main
from mempose.train.cli import main as train_main


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    assert synth_main(["--out", str(root), "--frames", "4", "--seed", "5", "--split", "train", "--no-progress"]) == 0
    return root


def train_args(data: Path, out: Path, *extra: str, iters: int = 2) -> list[str]:
    return ["--data", str(data), "--iters", str(iters), "--batch", "2", "--out", str(out), "--save-every", "1",
            "--log-every", "1", "--no-progress", "--threads", "1", *extra]


@pytest.fixture(scope="module")
def trained(synth_root, tmp_path_factory) -> Path:
    """A 2-iteration mempose-train checkpoint (optimizer and RNG state included)."""
    out = tmp_path_factory.mktemp("trained") / "ckpt.pt"
    assert train_main(train_args(synth_root, out)) == 0
    return out


def one_line(err: str, tool: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"mempose-{tool}: ")
    return lines[0]


def refused(argv: list[str], root: Path, capsys, reason: str, tool_main=train_main, tool: str = "train") -> None:
    """``argv`` exits 2 with one line containing ``reason`` and changes nothing under ``root``."""
    before = snapshot(root)
    assert tool_main(argv) == 2
    assert reason in one_line(capsys.readouterr().err, tool)
    assert_unchanged(before, root)


def test_existing_out_needs_resume_or_overwrite(trained, synth_root, tmp_path, capsys):
    out = tmp_path / "ckpt.pt"
    shutil.copy(trained, out)
    refused(train_args(synth_root, out), tmp_path, capsys, "exists; pass --resume to continue it or --overwrite")
    refused(train_args(synth_root, out, "--resume", "--overwrite"), tmp_path, capsys, "give one")
    old = read_checkpoint(out)["state_dict"]
    assert train_main(train_args(synth_root, out, "--overwrite", iters=1)) == 0  # from the start, over it
    new = read_checkpoint(out)
    assert new["train_meta"]["iterations"] == 1
    assert any(not torch.equal(old[key], value) for key, value in new["state_dict"].items())


def test_overwrite_replaces_only_a_mempose_checkpoint(synth_root, tmp_path, capsys):
    out = tmp_path / "thesis.pdf"
    out.write_bytes(b"%PDF-1.7 not a checkpoint")
    refused(train_args(synth_root, out, "--overwrite"), tmp_path, capsys, "is not a MemPose checkpoint")
    refused(["--preset", "tiny", "--out", str(out), "--overwrite"], tmp_path, capsys, "is not a MemPose checkpoint",
            init_main, "init")


def test_resume_refuses_a_checkpoint_it_cannot_continue(trained, synth_root, tmp_path, capsys):
    out = tmp_path / "ckpt.pt"
    shutil.copy(trained, out)
    refused(train_args(synth_root, out, "--resume", "--preset", "vits14"), tmp_path, capsys,
            "was trained with preset 'tiny' but this run builds 'vits14'")
    refused(train_args(synth_root, out, "--resume", "--memory-length", "0"), tmp_path, capsys,
            "was trained with memory_length 96")
    refused([*train_args(synth_root, out, "--resume"), "--batch", "4"], tmp_path, capsys,
            "was trained with --batch 2 but this run asks for 4")
    refused(train_args(synth_root, out, "--resume", "--seed", "7"), tmp_path, capsys, "--seed 0")
    refused(train_args(synth_root, out, "--resume", "--max-lr", "1e-3"), tmp_path, capsys, "--max-lr")
    # No --schedule-iters at the start means a schedule as long as --iters (2): another length is refused.
    refused(train_args(synth_root, out, "--resume", "--schedule-iters", "8"), tmp_path, capsys,
            "was trained with --schedule-iters 2 but this run asks for 8")
    fresh = tmp_path / "fresh.pt"  # mempose-init output: weights but no optimizer state
    assert init_main(["--preset", "tiny", "--out", str(fresh)]) == 0
    capsys.readouterr()
    refused(train_args(synth_root, fresh, "--resume"), tmp_path, capsys,
            "has no 'optimizer'; start from it with --init")


def test_resume_may_name_the_schedule_length_the_run_started_with(trained, synth_root, tmp_path):
    out = tmp_path / "ckpt.pt"
    shutil.copy(trained, out)
    assert train_main(train_args(synth_root, out, "--resume", "--schedule-iters", "2", iters=3)) == 0
    assert read_checkpoint(out)["train_meta"]["iterations"] == 3


def test_resume_with_no_checkpoint_yet_starts_fresh(synth_root, tmp_path):
    out = tmp_path / "new.pt"
    assert train_main(train_args(synth_root, out, "--resume", iters=1)) == 0
    assert read_checkpoint(out)["train_meta"]["iterations"] == 1


@pytest.mark.parametrize("change, reason", [
    (["--iters", "0"], "--iters must be a positive integer"),
    (["--batch", "0"], "--batch must be a positive integer"),
    (["--save-every", "0"], "--save-every must be a positive integer"),
    (["--log-every", "-1"], "--log-every must be a positive integer"),
    (["--cycles", "0"], "--cycles must be a positive integer"),
    (["--threads", "0"], "argument --threads: a thread count must be a whole number of at least 1"),
    (["--max-lr", "nan"], "--max-lr must be a positive number"),
    (["--data", "missing_folder"], "missing_folder: --data folder not found"),
    (["--loss-weight", "nocs"], "argument --loss-weight: 'nocs': expected NAME=VALUE"),
    (["--loss-weight", "nocs=heavy"], "argument --loss-weight: 'nocs=heavy': expected NAME=VALUE"),
    (["--loss-weight", "shape=1"], "--loss-weight shape: not a loss term; choose from pose, div, ocd"),
    (["--loss-weight", "nocs=-1"], "--loss-weight nocs=-1.0: a weight must be a finite number of 0 or more"),
    (["--loss-weight", "nocs=inf"], "--loss-weight nocs=inf: a weight must be a finite number of 0 or more"),
    (["--instance-weight", "mug"], "argument --instance-weight: 'mug': expected CLASS=WEIGHT"),
    (["--instance-weight", "teapot=2"], "--instance-weight teapot: not a class of the category set nocs"),
    (["--instance-weight", "mug=0"], "--instance-weight mug=0.0: a weight must be a finite number above 0"),
    (["--instance-weight", "mug=nan"], "--instance-weight mug=nan: a weight must be a finite number above 0"),
])
def test_bad_settings_are_refused_before_any_work(synth_root, tmp_path, monkeypatch, capsys, change, reason):
    monkeypatch.chdir(tmp_path)
    refused([*train_args(synth_root, tmp_path / "ckpt.pt"), *change], tmp_path, capsys, reason)


def test_existing_log_needs_resume_or_overwrite(synth_root, tmp_path, capsys):
    log = tmp_path / "train.log.jsonl"
    log.write_text('{"iter": 1, "total": 3.0}\n')
    out = tmp_path / "ckpt.pt"
    refused(train_args(synth_root, out, "--log", str(log)), tmp_path, capsys, "exists; pass --resume")
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes\n")
    refused(train_args(synth_root, out, "--log", str(notes), "--overwrite"), tmp_path, capsys,
            "is not a mempose-train loss log")
    assert train_main(train_args(synth_root, out, "--log", str(log), "--overwrite", iters=1)) == 0
    assert log.read_text().startswith('{"iter": 1, "lr"')


def test_init_needs_overwrite_for_an_existing_checkpoint(tmp_path, capsys):
    out = tmp_path / "init.pt"
    assert init_main(["--preset", "tiny", "--out", str(out), "--seed", "0"]) == 0
    capsys.readouterr()
    refused(["--preset", "tiny", "--out", str(out), "--seed", "1"], tmp_path, capsys,
            "exists; pass --overwrite", init_main, "init")
    old = read_checkpoint(out)["state_dict"]
    assert init_main(["--preset", "tiny", "--out", str(out), "--seed", "1", "--overwrite"]) == 0
    new = read_checkpoint(out)
    assert new["train_meta"]["seed"] == 1
    assert any(not torch.equal(old[key], value) for key, value in new["state_dict"].items())


def hostile_checkpoint(path: Path, payload_ran: Path) -> Path:
    class Hostile:
        def __reduce__(self):
            return (os.system, (f"touch {payload_ran}",))

    torch.save({"format": "mempose-checkpoint", "format_version": 1, "config": {}, "categories": [],
                "state_dict": Hostile(), "train_meta": {}, "extra": {}}, path)
    return path


def test_hostile_checkpoint_is_refused_unrun(synth_root, tmp_path, capsys):
    payload_ran = tmp_path / "payload_ran"
    evil = hostile_checkpoint(tmp_path / "evil.pt", payload_ran)
    for argv in (train_args(synth_root, tmp_path / "ckpt.pt", "--init", str(evil)),
                 train_args(synth_root, evil, "--resume")):
        before = snapshot(tmp_path)
        assert train_main(argv) == 2
        line = one_line(capsys.readouterr().err, "train")
        assert str(evil) in line and "refused, not loaded" in line and "weights_only" not in line
        assert not payload_ran.exists()
        assert_unchanged(before, tmp_path)


def test_next_save_removes_the_temp_file_of_a_killed_save(tmp_path):
    target = tmp_path / "ckpt.pt"
    writer = start_stuck_atomic_writer(target)
    writer.send_signal(signal.SIGKILL)
    writer.wait(timeout=60)
    (left,) = [p for p in tmp_path.iterdir()]
    assert left.name.startswith(".ckpt.pt.") and left.name.endswith(".tmp") and not target.exists()
    # near misses of the pattern, which are not the temp files of this target: kept
    for name in (".ckpt.pt.notes.tmp", ".ckpt.pt.abcdefgh.tmp.bak", "ckpt.pt.abcdefgh.tmp", ".ckpt.ptx.abcdefgh.tmp",
                 ".other.pt.abcdefgh.tmp"):
        (tmp_path / name).write_text("mine")
    (tmp_path / ".ckpt.pt.abcdefgh.tmp" / "inside").mkdir(parents=True)  # a folder is never a temp file
    kept = {p.name for p in tmp_path.iterdir()} - {left.name}
    before = {name: snapshot(tmp_path / name) for name in kept}
    atomic_torch_save({"x": torch.zeros(2)}, target)
    assert not left.exists()
    assert {p.name for p in tmp_path.iterdir()} == kept | {"ckpt.pt"}
    for name, snap in before.items():
        assert_unchanged(snap, tmp_path / name)
    assert torch.equal(torch.load(target, weights_only=True)["x"], torch.zeros(2))
