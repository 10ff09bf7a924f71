"""mempose-run --resume: a run killed with SIGKILL (a real subprocess, at several points) and resumed ends
with the outputs of an uninterrupted run, in frozen and in updating memory mode; a resume under other
settings or over a damaged poses.jsonl is refused and changes nothing."""
from __future__ import annotations

import io
import json
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from fsguard import assert_unchanged, snapshot

from mempose.memory_bank import MemoryBank
from mempose.runtime.run import main as run_main
from test_run_safety import (CHILD_TIMEOUT_S, one_line, run_args, run_child, six_frames, start_run,
                             strict_json_file, strict_json_lines, wait_for_lines)

FRAMES = 6
MODES = {"frozen": [], "update": ["--update-memory"]}


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    return six_frames(tmp_path_factory)


def without_timing(records: list[dict]) -> list[dict]:
    return [{key: value for key, value in record.items() if key != "timing_ms"} for record in records]


def outputs(out: Path, bank: Path | None) -> dict[str, object]:
    """Everything a run leaves that must not depend on interruptions (timings aside)."""
    state = {
        "poses": without_timing(strict_json_lines(out / "poses.jsonl")),
        "results": {p.name: p.read_bytes() for p in sorted((out / "results").glob("results_*.pkl"))},
        "vis": {p.name: p.read_bytes() for p in sorted((out / "vis").glob("*.png"))},
        "leftovers": sorted(p.name for d in (out, out / "results", out / "vis") for p in d.glob(".*.tmp")),
    }
    if bank is not None:
        state["bank"] = {k: v.tolist() for k, v in MemoryBank.load(bank).state().items()}
    return state


def checkpoint_lines(content: bytes) -> int:
    """The line count a memory_state.npz (given as bytes) belongs to."""
    with np.load(io.BytesIO(content)) as checkpoint:
        return json.loads(str(checkpoint["metadata"][()]))["lines"]


def kill_after(args: list[str], out: Path, lines: int, checkpointed: bool = False) -> int:
    """Start mempose-run, SIGKILL it once poses.jsonl has ``lines`` complete lines (``checkpointed``: and
    the memory checkpoint too); returns the lines it had."""
    child = start_run(args)
    seen = wait_for_lines(out / "poses.jsonl", lines, child)
    checkpoint = out / ".resume" / "memory_state.npz"
    while checkpointed and (not checkpoint.is_file() or checkpoint_lines(checkpoint.read_bytes()) < lines):
        assert child.poll() is None, "mempose-run ended before its checkpoint caught up"
        time.sleep(0.001)
    child.kill()
    assert child.wait(timeout=CHILD_TIMEOUT_S) == -signal.SIGKILL
    return seen


@pytest.mark.parametrize("mode", sorted(MODES))
def test_sigkill_and_resume_equal_an_uninterrupted_run(mode, tiny_model_dir, frames, tmp_path):
    bank = tmp_path / "bank.npz" if mode == "update" else None

    def args(out: Path, *extra: str) -> list[str]:
        saving = ["--save-memory", str(bank.with_name(f"{out.name}.npz"))] if bank else []
        return run_args(tiny_model_dir, frames, out, "--vis", *MODES[mode], *saving, *extra)

    reference = tmp_path / "reference"
    done = run_child(args(reference))
    assert done.returncode == 0, done.stderr
    expected = outputs(reference, bank and bank.with_name("reference.npz"))
    assert len(expected["poses"]) == FRAMES

    out = tmp_path / "resumed"
    assert kill_after(args(out), out, 1, checkpointed=bank is not None) < FRAMES
    checkpoint = out / ".resume" / "memory_state.npz"
    early_checkpoint = checkpoint.read_bytes() if bank else None
    lines = kill_after(args(out, "--resume"), out, 3)
    assert lines < FRAMES
    if bank:
        # A kill between a line and its checkpoint leaves the checkpoint behind: the resume redoes those frames.
        checkpoint.write_bytes(early_checkpoint)
    with open(out / "poses.jsonl", "ab") as handle:  # a kill in the middle of writing a line
        handle.write(b'{"frame": "test/scene_2/00')
    done = run_child(args(out, "--resume"))
    assert done.returncode == 0, done.stderr
    assert outputs(out, bank and bank.with_name("resumed.npz")) == expected
    summary = strict_json_file(out / "summary.json")
    assert summary["frames"] == FRAMES and summary["interrupted"] is False
    kept = checkpoint_lines(early_checkpoint) if bank else lines
    assert summary["resumed_after_lines"] == kept

    # Resuming a finished run changes no output.
    done = run_child(args(out, "--resume"))
    assert done.returncode == 0, done.stderr
    assert outputs(out, bank and bank.with_name("resumed.npz")) == expected


def test_resume_under_other_settings_is_refused(tiny_model_dir, frames, tmp_path, capsys):
    out = tmp_path / "out"
    assert run_main(run_args(tiny_model_dir, frames, out, "--update-memory")) == 0
    before = snapshot(tmp_path)
    other_model = tmp_path / "other_model"
    for extra, setting in ((["--seed", "1", "--update-memory"], "'seed'"), ([], "'memory_mode'"),
                           (["--update-memory", "--vis"], "'vis'"),
                           (["--update-memory", "--intrinsics", "600,600,320,240"], "'intrinsics'"),
                           (["--update-memory", "--max-pixels", "1000000"], "'max_pixels'")):
        assert run_main(run_args(tiny_model_dir, frames, out, "--resume", *extra)) == 2
        line = one_line(capsys.readouterr().err)
        assert f"setting {setting} differs" in line, line
    assert_unchanged(before, tmp_path)
    shutil.copytree(tiny_model_dir, other_model)
    before = snapshot(tmp_path)
    assert run_main(run_args(other_model, frames, out, "--resume", "--update-memory")) == 2
    assert "setting 'model' differs" in one_line(capsys.readouterr().err)
    assert_unchanged(before, tmp_path)


def test_resume_over_a_damaged_poses_jsonl_is_refused(tiny_model_dir, frames, tmp_path, capsys):
    out = tmp_path / "out"
    assert run_main(run_args(tiny_model_dir, frames, out)) == 0
    lines = (out / "poses.jsonl").read_text().splitlines(keepends=True)
    for damaged, reason in (([lines[0], "not json\n", *lines[2:]], "line 2 is not a complete frame record"),
                            ([lines[1], lines[0], *lines[2:]], "line 1 is frame"),
                            ([lines[0], lines[1].replace('"timing_ms": {', '"timing_ms": {"x": NaN, '),
                              *lines[2:]], "line 2 is not a complete frame record")):
        (out / "poses.jsonl").write_text("".join(damaged))
        before = snapshot(tmp_path)
        assert run_main(run_args(tiny_model_dir, frames, out, "--resume")) == 2
        assert reason in one_line(capsys.readouterr().err)
        assert_unchanged(before, tmp_path)


def test_updating_resume_without_its_memory_checkpoint_is_refused(tiny_model_dir, frames, tmp_path, capsys):
    out = tmp_path / "out"
    assert run_main(run_args(tiny_model_dir, frames, out, "--update-memory")) == 0
    (out / ".resume" / "memory_state.npz").unlink()
    before = snapshot(tmp_path)
    assert run_main(run_args(tiny_model_dir, frames, out, "--resume", "--update-memory")) == 2
    assert "memory_state.npz is missing" in one_line(capsys.readouterr().err)
    assert_unchanged(before, tmp_path)


def test_memory_checkpoint_holds_the_bank_and_noise_state_of_its_lines(tiny_model_dir, frames, tmp_path):
    out = tmp_path / "out"
    bank_path = tmp_path / "bank.npz"
    assert run_main(run_args(tiny_model_dir, frames, out, "--update-memory", "--save-memory", str(bank_path))) == 0
    with np.load(out / ".resume" / "memory_state.npz") as checkpoint:
        meta = json.loads(str(checkpoint["metadata"][()]))
        arrays = {key: checkpoint[key] for key in ("bank", "fill", "fifo_ptr")}
    assert meta["lines"] == FRAMES and meta["rng"]["bit_generator"] == "PCG64"
    saved = MemoryBank.load(bank_path).state()
    assert all(np.array_equal(saved[key], arrays[key]) for key in arrays)
    model_bank = MemoryBank.load(tiny_model_dir / "memory_bank.npz").state()["bank"]
    assert not np.array_equal(arrays["bank"], model_bank)  # the memory was really updated
