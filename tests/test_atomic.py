"""Atomic writes: killed writers' temporary files are removed by the next clean save, live ones never."""
from __future__ import annotations

import signal

import numpy as np
from fsguard import start_stuck_atomic_writer

from mempose.atomic import atomic_write_bytes, temp_name_pattern
from mempose.memory_bank import MemoryBank


def temps(folder, target):
    pattern = temp_name_pattern(target)
    return sorted(p.name for p in folder.iterdir() if pattern.fullmatch(p.name))


def test_a_live_writer_keeps_its_temp_file_and_a_killed_one_loses_it(tmp_path):
    target = tmp_path / "bank.npz"
    killed, live = start_stuck_atomic_writer(target), start_stuck_atomic_writer(target)
    try:
        killed.send_signal(signal.SIGKILL)
        killed.wait(timeout=60)
        left = temps(tmp_path, target)
        assert len(left) == 2 and any(f".{live.pid}-" in name for name in left)
        bank = MemoryBank(np.zeros((2, 3, 4), np.float32), np.zeros(2, np.int64), np.zeros(2, np.int64),
                          strategy="merge", categories=["a", "b"])
        bank.save(target)  # a clean save: the killed writer's file goes, the live one's stays
        assert [name for name in temps(tmp_path, target)] == [n for n in left if f".{live.pid}-" in n]
        assert MemoryBank.load(target).state()["bank"].shape == (2, 3, 4)
    finally:
        live.send_signal(signal.SIGKILL)
        live.wait(timeout=60)


def test_plain_writes_leave_other_files_alone_and_durable_off_still_replaces(tmp_path):
    target = tmp_path / "summary.json"
    stranger = tmp_path / ".summary.json.123-abcdefgh.tmp"  # pid 123 is not ours; a plain write never cleans
    stranger.write_text("not ours to judge")
    atomic_write_bytes(target, b"{}", durable=False)
    atomic_write_bytes(target, b"[]")
    assert target.read_bytes() == b"[]" and stranger.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([target.name, stranger.name])
