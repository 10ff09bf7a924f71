"""Atomic file writes (NumPy-free, torch-free): outputs mempose replaces in place go through :func:`atomic_write`.

The content goes to a temporary file in the target's directory (``.<target>.<pid>-<random>.tmp``), is
flushed and fsynced, gets the permissions of the file it replaces (0644 for a new one: mkstemp would
leave 0600), and is renamed over the target with ``os.replace``; the directory is fsynced afterwards
where the platform allows. A reader sees the old file or the new one, never a partial one; if anything
fails (including Ctrl-C) the old file is untouched and the temporary file is removed.

A write killed outright (SIGKILL, power loss) leaves its temporary file behind. The writer's pid in the
name tells a stale one (its process is gone) from a live write of another process, so
``clean_stale=True`` (bank and checkpoint saves) removes exactly those and nothing else.
"""
from __future__ import annotations

import contextlib
import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

__all__ = ["atomic_write", "atomic_write_bytes", "fsync_directory", "remove_stale_temps", "temp_name_pattern"]

TEMP_SUFFIX = ".tmp"


def _temp_prefix(target: Path) -> str:
    return f".{target.name}.{os.getpid()}-"


def temp_name_pattern(target: str | os.PathLike) -> re.Pattern[str]:
    """Names of this module's temporary files for ``target``; group 1 is the writer's pid."""
    name = Path(target).name
    return re.compile(re.escape(f".{name}.") + r"(\d+)-[a-z0-9_]{8}" + re.escape(TEMP_SUFFIX))


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True  # maybe another thread of ours writing the same target
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by another user
    return True


def remove_stale_temps(target: str | os.PathLike) -> list[Path]:
    """Remove temporary files of killed atomic writes of ``target``; returns what was removed.

    Only regular files named by :func:`temp_name_pattern` whose writer process no longer exists.
    """
    target = Path(target)
    if not target.parent.is_dir():
        return []
    pattern = temp_name_pattern(target)
    removed = []
    with os.scandir(target.parent) as entries:
        for entry in entries:
            match = pattern.fullmatch(entry.name)
            if match is None or not entry.is_file(follow_symlinks=False) or _process_alive(int(match.group(1))):
                continue
            with contextlib.suppress(FileNotFoundError):
                os.unlink(entry.path)
                removed.append(Path(entry.path))
    return removed


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None], *, durable: bool = True,
                 clean_stale: bool = False) -> None:
    """Call ``write(handle)`` on a temporary binary file and move it over ``path`` atomically.

    ``durable=False`` skips the fsyncs: still atomic for readers, but after a power loss the old content
    may come back (for checkpoints that are only a shortcut). ``clean_stale`` first removes temporary
    files that killed writes of ``path`` left (see the module docstring).
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    if clean_stale:
        remove_stale_temps(target)
    fd, tmp_name = tempfile.mkstemp(prefix=_temp_prefix(target), suffix=TEMP_SUFFIX, dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            if durable:
                os.fsync(handle.fileno())
        os.chmod(tmp_name, target.stat().st_mode & 0o777 if target.exists() else 0o644)
        os.replace(tmp_name, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        raise
    if durable:
        fsync_directory(target.parent)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, durable: bool = True,
                       clean_stale: bool = False) -> None:
    atomic_write(path, lambda handle: handle.write(data), durable=durable, clean_stale=clean_stale)


def fsync_directory(directory: Path) -> None:
    """Make a rename durable where the platform allows opening a directory (POSIX)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
