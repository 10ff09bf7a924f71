"""mempose-run's OUT folder: the files it writes, its lock, --overwrite, --resume and the memory checkpoint.

What mempose-run writes in OUT (and the only files it ever deletes there; anything else in OUT is the
user's and is left alone):

* ``poses.jsonl``: one line per frame, written whole and fsynced as each frame finishes (strict JSON:
  a non-finite pose is that object's error, never a ``NaN`` token);
* ``results/results_<k>.pkl`` in the NOCS evaluation format, ``vis/<frame>.png`` with ``--vis``;
* ``summary.json`` (written last; ``interrupted: true`` after SIGINT / SIGTERM), ``error.log`` (the
  traceback of an unexpected failure);
* ``.resume/settings.json`` (the settings of the run, checked by ``--resume``) and, with updating
  memory, ``.resume/memory_state.npz`` (the bank and its noise generator after the last complete line,
  written atomically after each line);
* ``.mempose-run.lock``: an exclusive ``flock`` held for the whole run (pid and start time inside), so
  that a second run into the same OUT is refused instead of interleaving lines.

An OUT holding outputs of an earlier run is refused unless ``--overwrite`` (clears exactly the files
above, ``summary.json`` first) or ``--resume`` (continues an interrupted or killed run with the same
settings: complete lines are kept, a truncated last line is dropped and its frame redone, so the final
outputs equal an uninterrupted run's).
"""
from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import re
import sys
import tempfile
import time
import traceback
import zipfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mempose.atomic import atomic_write
from mempose.cli_common import UsageError  # exit status 2, one line
from mempose.data.frames import SMALL_FILE_MAX_BYTES
from mempose.memory_bank import MemoryBank, MemoryBankError
from mempose.memory_bank.bank import bank_checksum, read_bank_archive
from mempose.runtime.predictor import STAGES
from mempose.runtime.session import PoseSession

# The files mempose-run writes in OUT (see the module docstring).
POSES_FILE = "poses.jsonl"
SUMMARY_FILE = "summary.json"
ERROR_LOG_FILE = "error.log"
RESULTS_DIR = "results"
VIS_DIR = "vis"
RESUME_DIR = ".resume"
SETTINGS_FILE = f"{RESUME_DIR}/settings.json"
MEMORY_STATE_FILE = f"{RESUME_DIR}/memory_state.npz"
LOCK_FILE = ".mempose-run.lock"
# Single files, in the order --overwrite deletes them: summary.json first, so that a clear that is
# killed half-way never leaves a summary of the earlier run beside fewer lines.
SINGLE_OUTPUTS = (SUMMARY_FILE, SETTINGS_FILE, MEMORY_STATE_FILE, POSES_FILE, ERROR_LOG_FILE)
RESULTS_NAME = re.compile(r"results_(\d{6,})\.pkl")
BANK_ARCHIVE_MEMBERS = {"bank.npy", "fill.npy", "fifo_ptr.npy", "metadata.npy"}  # MemoryBank.save's npz
MAX_LINE_BYTES = 256 << 20  # a longer "line" of poses.jsonl is not one mempose-run wrote (memory bound)
LOCK_INFO_BYTES = 4096
LOCK_ATTEMPTS = 10  # x LOCK_RETRY_S: rides over another run's brief read-only probe of the lock
LOCK_RETRY_S = 0.05



def read_small_json(path: Path) -> Any:
    """A small JSON file (camera, settings) without NaN / Infinity; ValueError above SMALL_FILE_MAX_BYTES."""
    size = path.stat().st_size
    if size > SMALL_FILE_MAX_BYTES:
        raise ValueError(f"{size} bytes, above the {SMALL_FILE_MAX_BYTES} such a file may have")
    return json.loads(path.read_text(), parse_constant=_reject_constant)


def strict_json(value: Any, **kwargs: Any) -> str:
    """JSON without NaN / Infinity tokens (a non-finite value is a bug: ValueError, never written)."""
    return json.dumps(value, allow_nan=False, **kwargs)


def _reject_constant(token: str) -> None:
    raise ValueError(f"non-standard JSON constant {token}")

def is_bank_archive(path: Path) -> bool:
    """Whether ``path`` is an npz written by MemoryBank.save (only its zip directory is read)."""
    try:
        with zipfile.ZipFile(path) as archive:
            return BANK_ARCHIVE_MEMBERS <= set(archive.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def check_save_memory_target(path: str, out_dir: Path, replace_allowed: bool) -> None:
    """``--save-memory PATH``: a file in an existing folder, never a file mempose did not write."""
    target = Path(path)
    if target.is_dir():
        raise UsageError(f"--save-memory {path}: is a folder; give a file path such as {target / 'bank.npz'}")
    if not target.parent.is_dir():
        raise UsageError(f"--save-memory {path}: folder {target.parent} does not exist")
    if target.resolve() in {(out_dir / name).resolve() for name in SINGLE_OUTPUTS}:
        raise UsageError(f"--save-memory {path}: is one of mempose-run's own outputs in {out_dir}")
    if target.exists() or target.is_symlink():
        if not replace_allowed:
            raise UsageError(f"--save-memory {path}: exists; pass --overwrite to replace a bank written earlier")
        if target.is_symlink() or not target.is_file() or not is_bank_archive(target):
            raise UsageError(f"--save-memory {path}: exists and is not a memory bank file; refusing to replace it")


def results_path(out_dir: Path, index: int) -> Path:
    return out_dir / RESULTS_DIR / f"results_{index:06d}.pkl"


def vis_path(out_dir: Path, name: str) -> Path:
    return out_dir / VIS_DIR / (name.replace("/", "__") + ".png")


# ------------------------------------------------------------------------------- memory checkpoint
class MemoryCheckpoint:
    """``OUT/.resume/memory_state.npz``: the updating bank and its noise generator after N complete lines.

    Written atomically after every line (updating memory only), so a killed run resumes with exactly the
    memory the next frame would have seen. ``committed`` keeps the last written state: an interrupt in
    the middle of a frame saves that (``--save-memory``), not a bank holding half a frame's updates.
    """

    def __init__(self, out_dir: Path, session: PoseSession) -> None:
        self.path = out_dir / MEMORY_STATE_FILE
        self.session = session
        self.committed: MemoryBank | None = None

    def commit(self, lines: int) -> None:
        bank = self.session.bank
        state = bank.state()
        meta = strict_json({"lines": lines, "rng": self.session.rng.bit_generator.state,
                            "sha256": bank_checksum(state["bank"], state["fill"], state["fifo_ptr"])})
        atomic_write(self.path, lambda handle: np.savez(handle, metadata=np.array(meta), **state))
        self.committed = bank_like(bank, state)

    @staticmethod
    def read_lines(path: Path) -> int:
        """The line count a checkpoint belongs to (UsageError when it cannot be read)."""
        return int(read_memory_state(path)[1]["lines"])

    def restore(self) -> int:
        """Put the checkpoint's bank and generator into the session; returns its line count."""
        bank = self.session.bank
        arrays, meta = read_memory_state(self.path, bank.shape)
        if bank_checksum(arrays["bank"], arrays["fill"], arrays["fifo_ptr"]) != meta.get("sha256"):
            raise UsageError(f"--resume: {self.path}: checksum mismatch; cannot continue exactly (use --overwrite)")
        try:
            restored = bank_like(bank, arrays)
            self.session.rng.bit_generator.state = meta["rng"]
        except (KeyError, TypeError, ValueError) as exc:
            raise UsageError(f"--resume: {self.path}: unusable memory state ({exc}); use --overwrite") from None
        self.session.bank = restored
        self.committed = bank_like(restored, restored.state())
        return int(meta["lines"])


def bank_like(bank: MemoryBank, state: dict[str, np.ndarray]) -> MemoryBank:
    """A bank with ``bank``'s settings and the buffers ``state``."""
    return MemoryBank(state["bank"], state["fill"], state["fifo_ptr"], strategy=bank.strategy,
                      gumbel_scale=bank.gumbel_scale, topk=bank.topk, categories=bank.categories, mode=bank.mode)


def read_memory_state(path: Path, bank_shape: tuple[int, int, int] | None = None
                      ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The bank, fill and fifo_ptr arrays of a checkpoint and its metadata (lines, rng, sha256).

    The archive is read by :func:`~mempose.memory_bank.bank.read_bank_archive`: every member's header is
    checked (dtype, shape, ``bank_shape`` when given, size bounds) before its data is read, so a damaged or
    foreign file cannot make the resume read more than a bank's worth.
    """
    try:
        arrays = read_bank_archive(path, bank_shape)
        meta = json.loads(str(arrays.pop("metadata")[()]), parse_constant=_reject_constant)
        if not isinstance(meta, dict) or not isinstance(meta.get("lines"), int) or meta["lines"] < 0:
            raise ValueError("metadata has no line count")
    except FileNotFoundError:
        raise UsageError(f"--resume: {path} is missing: the updating memory cannot be continued exactly "
                         f"(use --overwrite)") from None
    except (MemoryBankError, OSError, ValueError) as exc:
        raise UsageError(f"--resume: {path}: unreadable memory state ({exc}); use --overwrite") from None
    return arrays, meta


# ------------------------------------------------------------------------------------------ runner
@dataclass
class LineTally:
    """What the summary needs of one ``poses.jsonl`` line (kept small: a resume holds one per frame)."""

    status: str
    objects: int
    objects_failed: int
    warnings: int
    timing_ms: dict[str, float]

    @classmethod
    def of(cls, record: dict[str, Any]) -> LineTally:
        objects = record["objects"]
        return cls(str(record["status"]), len(objects), sum(o["status"] != "ok" for o in objects),
                   len(record["warnings"]), {stage: float(record["timing_ms"].get(stage, 0.0)) for stage in STAGES})


def lock_holder(out_dir: Path) -> str | None:
    """Who holds OUT's lock, as a phrase, or None when nobody does (only reads)."""
    try:
        fd = os.open(out_dir / LOCK_FILE, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:
        return None  # no lock file (or not one of ours): nobody holds it
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return describe_lock_owner(fd)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def describe_lock_owner(fd: int) -> str:
    try:
        owner = json.loads(os.pread(fd, LOCK_INFO_BYTES, 0))
        return f"mempose-run pid {int(owner['pid'])} (started {owner['started']})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another mempose-run (its pid is not written yet)"


class OutLock:
    """Exclusive ``flock`` on ``OUT/.mempose-run.lock`` for the whole run; the kernel drops it when the
    process dies, so a killed run leaves no stale lock. The file stays (deleting a lock file races)."""

    def __init__(self, out_dir: Path) -> None:
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / LOCK_FILE
        try:
            self.fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as exc:
            raise UsageError(f"{path}: cannot open the lock file ({exc.strerror})") from None
        for attempt in range(LOCK_ATTEMPTS):
            try:
                fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if attempt == LOCK_ATTEMPTS - 1:
                    owner = describe_lock_owner(self.fd)
                    os.close(self.fd)
                    raise UsageError(f"{out_dir} is in use by {owner}") from None
                time.sleep(LOCK_RETRY_S)
        started = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, json.dumps({"pid": os.getpid(), "started": started}).encode(), 0)
        self.out_dir = out_dir

    def release(self) -> None:
        os.close(self.fd)


def _written_here(folder: str, name: str, vis_names: frozenset[str] = frozenset()) -> bool:
    """Whether mempose-run writes a file called ``name`` in OUT's sub-folder ``folder`` ("" = OUT itself).

    In ``vis/`` only the PNGs named after a frame (``vis_names``) are the tool's: a user's own image there
    is never taken for one.
    """
    if folder == RESULTS_DIR:
        return RESULTS_NAME.fullmatch(name) is not None
    if folder == VIS_DIR:
        return name in vis_names
    return f"{folder}/{name}".lstrip("/") in SINGLE_OUTPUTS


def _logged_frames(out_dir: Path) -> set[str]:
    """The frame names in OUT/poses.jsonl (an earlier run drew its vis files under these names)."""
    names: set[str] = set()
    path = out_dir / POSES_FILE
    if not path.is_file():
        return names
    with open(path, "rb") as handle:
        for line in handle:
            try:
                record = json.loads(line)
            except ValueError:  # a line cut by a kill
                continue
            if isinstance(record, dict) and isinstance(record.get("frame"), str):
                names.add(record["frame"])
    return names


def _atomic_temp_of(name: str) -> str | None:
    """The target of a temporary file of mempose.atomic (``.<target>.<random>.tmp``), else None."""
    if not (name.startswith(".") and name.endswith(".tmp")) or name.count(".") < 3:
        return None
    return name[1:-len(".tmp")].rsplit(".", 1)[0]


def tool_files(out_dir: Path, names: Iterable[str] = ()) -> Iterator[Path]:
    """Every file mempose-run has written in OUT (temporary files a kill left included), summary.json first.

    ``names``: the frames of the run at hand; with the frames of OUT/poses.jsonl they name the vis files.
    """
    vis_names = frozenset(vis_path(out_dir, name).name for name in (*names, *_logged_frames(out_dir)))
    for name in SINGLE_OUTPUTS:
        path = out_dir / name
        if path.exists() or path.is_symlink():
            yield path
    for folder in ("", RESUME_DIR, RESULTS_DIR, VIS_DIR):
        directory = out_dir / folder
        if not directory.is_dir() or directory.is_symlink():
            continue
        with os.scandir(directory) as entries:
            for entry in entries:
                if not entry.is_file(follow_symlinks=False):
                    continue
                target = _atomic_temp_of(entry.name)
                if target is not None and _written_here(folder, target, vis_names) or \
                        folder in (RESULTS_DIR, VIS_DIR) and _written_here(folder, entry.name, vis_names):
                    yield Path(entry.path)


def check_out_layout(out_dir: Path) -> None:
    """OUT and the names mempose-run writes must be what it would write: folders and regular files."""
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"--out {out_dir}: exists and is not a folder")
    for name in (RESULTS_DIR, VIS_DIR, RESUME_DIR):
        path = out_dir / name
        if (path.exists() or path.is_symlink()) and (path.is_symlink() or not path.is_dir()):
            raise UsageError(f"{path}: exists and is not a folder; mempose-run writes its {name} there")
    for name in (*SINGLE_OUTPUTS, LOCK_FILE):
        path = out_dir / name
        if (path.exists() or path.is_symlink()) and (path.is_symlink() or not path.is_file()):
            raise UsageError(f"{path}: exists and is not a regular file; mempose-run did not write it, move it away")


@dataclass
class ResumePoint:
    """Where ``--resume`` continues: ``lines`` complete lines (``offset`` bytes) are kept."""

    lines: int
    offset: int
    tallies: list[LineTally]  # of the kept lines, for the summary


def scan_poses(path: Path, names: list[str]) -> tuple[list[int], list[LineTally]]:
    """Byte offsets after each complete line of ``poses.jsonl`` (0 first) and the lines' tallies.

    A last line without its newline is what a kill leaves: dropped (the frame is redone). Any other
    damage, or a line of another frame than the run's order says, refuses the resume.
    """
    offsets: list[int] = [0]
    tallies: list[LineTally] = []
    if not path.is_file():
        return offsets, tallies
    with open(path, "rb") as handle:
        while True:
            line = handle.readline(MAX_LINE_BYTES + 1)
            if not line:
                break
            if not line.endswith(b"\n"):
                if len(line) > MAX_LINE_BYTES:
                    raise UsageError(f"--resume: {path}: line {len(tallies) + 1} is longer than "
                                     f"{MAX_LINE_BYTES} bytes; not a poses.jsonl of mempose-run")
                break
            number = len(tallies) + 1
            try:
                record = json.loads(line, parse_constant=_reject_constant)
                frame, tally = record["frame"], LineTally.of(record)
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                raise UsageError(f"--resume: {path}: line {number} is not a complete frame record ({exc}); "
                                 f"use --overwrite") from None
            if number > len(names) or frame != names[number - 1]:
                expected = names[number - 1] if number <= len(names) else "no frame"
                raise UsageError(f"--resume: {path}: line {number} is frame {frame!r}, the run's frame "
                                 f"{number} is {expected!r}; use --overwrite")
            tallies.append(tally)
            offsets.append(offsets[-1] + len(line))
    return offsets, tallies


def plan_resume(out_dir: Path, settings: dict[str, Any], names: list[str]) -> ResumePoint:
    """Check that OUT holds a run with these settings and find where to continue (reads only)."""
    settings_path = out_dir / SETTINGS_FILE
    if not settings_path.is_file():
        raise UsageError(f"--resume: {settings_path} not found: {out_dir} holds no run of mempose-run to continue")
    try:
        recorded = read_small_json(settings_path)
        if not isinstance(recorded, dict):
            raise ValueError("not a JSON object")
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise UsageError(f"--resume: {settings_path}: unreadable ({exc}); use --overwrite") from None
    for key, value in settings.items():
        if recorded.get(key) != value:
            raise UsageError(f"--resume: setting {key!r} differs from the run in {out_dir} "
                             f"({recorded.get(key)!r} there, {value!r} now); use the same settings or --overwrite")
    offsets, tallies = scan_poses(out_dir / POSES_FILE, names)
    keep = len(tallies)
    if settings["memory_mode"] == "update" and keep:
        # The checkpoint follows its line; a kill between the two leaves it one line behind: redo that frame.
        checkpoint_lines = MemoryCheckpoint.read_lines(out_dir / MEMORY_STATE_FILE)
        if checkpoint_lines > keep:
            raise UsageError(f"--resume: {out_dir / MEMORY_STATE_FILE} belongs to {checkpoint_lines} lines but "
                             f"{POSES_FILE} has {keep}; use --overwrite")
        keep = checkpoint_lines
    return ResumePoint(keep, offsets[keep], tallies[:keep])


def plan_output(out_dir: Path, settings: dict[str, Any], names: list[str], *, resume: bool, overwrite: bool,
                check_lock: bool = True) -> ResumePoint | None:
    """Refuse an OUT this run must not write (UsageError); the resume point with --resume. Reads only."""
    check_out_layout(out_dir)
    if check_lock:
        owner = lock_holder(out_dir)
        if owner:
            raise UsageError(f"{out_dir} is in use by {owner}")
    if resume:
        if not out_dir.is_dir():
            raise UsageError(f"--resume: {out_dir} not found: nothing to continue")
        return plan_resume(out_dir, settings, names)
    if not overwrite:
        earlier = next(tool_files(out_dir, names), None)
        if earlier is not None:
            raise UsageError(f"{out_dir} holds outputs of an earlier run ({earlier.relative_to(out_dir)}); pass "
                             f"--overwrite to replace them, --resume to continue, or choose another --out")
    return None


def clear_outputs(out_dir: Path, names: Iterable[str] = ()) -> None:
    """--overwrite: delete every file mempose-run wrote in OUT, nothing else: summary.json first, poses.jsonl
    last (it names the vis files, so a killed --overwrite can still find them)."""
    paths = list(tool_files(out_dir, names))
    for path in sorted(paths, key=lambda p: {SUMMARY_FILE: 0, POSES_FILE: 2}.get(p.name, 1)):
        path.unlink()


def prepare_resume(out_dir: Path, point: ResumePoint, names: list[str]) -> None:
    """Delete the old summary, cut ``poses.jsonl`` back to the kept lines, delete the redone frames' outputs."""
    with contextlib.suppress(FileNotFoundError):
        (out_dir / SUMMARY_FILE).unlink()  # first: it describes fewer lines than the finished run will have
    poses = out_dir / POSES_FILE
    if poses.is_file():
        os.truncate(poses, point.offset)
    redone = {vis_path(out_dir, name).name for name in names[point.lines:]}
    for path in list(tool_files(out_dir, names)):
        result = RESULTS_NAME.fullmatch(path.name) if path.parent.name == RESULTS_DIR else None
        if (_atomic_temp_of(path.name) is not None or result is not None and int(result.group(1)) >= point.lines
                or path.parent.name == VIS_DIR and path.name in redone):
            path.unlink()


def log_internal_error(out_dir: Path | None) -> Path:
    """Append the current exception's traceback to OUT/error.log (a temporary file when OUT is not ours)."""
    stamp = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    text = f"--- {stamp} mempose-run {' '.join(sys.argv[1:])}\n{traceback.format_exc()}"
    if out_dir is not None:
        path = out_dir / ERROR_LOG_FILE
        with open(path, "a") as handle:
            handle.write(text)
        return path
    fd, name = tempfile.mkstemp(prefix="mempose-run-error-", suffix=".log")
    with os.fdopen(fd, "w") as handle:
        handle.write(text)
    return Path(name)
