"""Disk snapshots for the hostile-input tests: prove that a refused command changed nothing on disk.

``snapshot(root)`` records every path below ``root`` (files by size, mtime and sha256, symlinks by
target, folders by presence); ``assert_unchanged(before, root)`` fails naming each path that appeared,
vanished or changed. Tests import it as ``from fsguard import snapshot, assert_unchanged`` (pytest puts
``tests/`` on ``sys.path``). ``start_stuck_atomic_writer`` leaves a real atomic write half done, for the
tests of what a killed write leaves behind.
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path


def snapshot(root: str | os.PathLike) -> dict[str, tuple]:
    root = Path(root)
    state: dict[str, tuple] = {}
    if not root.exists() and not root.is_symlink():
        return state
    if root.is_symlink() or root.is_file():
        return {".": _entry(root)}
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in dirnames + filenames:
            path = Path(dirpath) / name
            state[path.relative_to(root).as_posix()] = _entry(path)
    return state


def _entry(path: Path) -> tuple:
    if path.is_symlink():
        return ("link", os.readlink(path))
    if path.is_dir():
        return ("dir",)
    stat = path.stat()
    return ("file", stat.st_size, stat.st_mtime_ns, hashlib.sha256(path.read_bytes()).hexdigest())


def changes(before: dict[str, tuple], after: dict[str, tuple]) -> list[str]:
    out = [f"appeared: {p}" for p in sorted(set(after) - set(before))]
    out += [f"vanished: {p}" for p in sorted(set(before) - set(after))]
    out += [f"changed: {p}" for p in sorted(set(before) & set(after)) if before[p] != after[p]]
    return out


def assert_unchanged(before: dict[str, tuple], root: str | os.PathLike) -> None:
    diff = changes(before, snapshot(root))
    assert not diff, "disk changed: " + "; ".join(diff[:20])


_STUCK_WRITER = """
import sys, time
from mempose.atomic import atomic_write
def write(handle):
    handle.write(b"half a file")
    handle.flush()
    print("writing", flush=True)
    time.sleep(600)
atomic_write(sys.argv[1], write)
"""


def start_stuck_atomic_writer(target: str | os.PathLike) -> subprocess.Popen:
    """A process inside ``mempose.atomic.atomic_write(target)`` with its temporary file written, asleep."""
    writer = subprocess.Popen([sys.executable, "-c", _STUCK_WRITER, str(target)], stdout=subprocess.PIPE, text=True)
    assert writer.stdout.readline().strip() == "writing"
    return writer
