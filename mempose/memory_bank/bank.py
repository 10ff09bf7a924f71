"""NumPy twin of MemPose's category memory (:mod:`mempose.model.memory`), for the CPU runtime.

The exported ONNX graphs are stateless: ``memory_read.onnx`` takes the (B, L, D) rows of each
object's category as an input. The state between frames lives here, in plain NumPy, and follows
the rules of the torch ``CategoryMemory`` line by line, so that given the same noise both produce
identical buffers. This module must not import torch.

Conventions
-----------
* ``bank``: (K, L, D) float32, one block of L rows per category (K categories, D = entry width).
  ``fill``: (K,) int64, entries pushed per category so far (saturates at L). ``fifo_ptr``: (K,)
  int64, the slot the FIFO rule overwrites next. These are the ``memory.bank``, ``memory.fill`` and
  ``memory.fifo_ptr`` buffers of the torch state dict.
* A category is *warm* once ``fill[c] == L``. Until then each incoming entry is pushed into slot
  ``fill[c]`` and the read is off for that category (the caller keeps F_global).
* :meth:`MemoryBank.update` applies a batch of entries **one at a time in batch order**; rows read
  afterwards see all of them (update before read, the paper's "pre-update").
* Strategies once warm: ``merge`` averages the most cosine-similar row with the entry,
  ``0.5 * (row + entry)`` in float32; ``merge_gumbel`` picks argmax of ``cos + lambda * g`` with
  ``g = -log(-log(clip(u, 1e-12, 1 - 1e-12)))`` in float64; ``merge_topk`` sorts the similarities
  descending (stable: ties keep the lower index first) and picks position ``floor(u[0] * k)``
  clamped to ``k - 1``; ``fifo`` overwrites slot ``fifo_ptr[c]`` and advances it modulo L (the
  pointer does not move during warm-up).
* Cosine similarity is float64, an elementwise product summed over the last axis (no matmul), with
  the norm product clamped at 1e-12; ties go to the lowest index (``np.argmax``).
* Noise: a (B, L) float32 array of uniforms in [0, 1), one row per incoming entry, drawn for every
  entry whatever the strategy or warm-up state (so the stream does not depend on the data); drawn
  from the bank's ``np.random.Generator`` when not given.
* Mode: ``frozen`` (the paper's inference protocol) or ``update``. :meth:`MemoryBank.update` always
  applies; :meth:`MemoryBank.step` (what the runtime calls per frame) updates only in ``update``
  mode, then returns the rows to read and the warm mask.

File format (:meth:`MemoryBank.save` / :meth:`MemoryBank.load`)
--------------------------------------------------------------
An uncompressed ``.npz`` holding ``bank`` (float32), ``fill`` and ``fifo_ptr`` (int64) and
``metadata``, a 0-d unicode array with a JSON object: ``format_version``, ``strategy``,
``gumbel_scale``, ``topk``, ``categories`` (list of names or null), ``shape`` [K, L, D] and
``sha256``, the hex digest of the C-order little-endian bytes of bank, fill and fifo_ptr, in that
order. The mode and the random generator are runtime choices and are not stored.
"""

from __future__ import annotations

import copy as _copy
import hashlib
import json
import math
import os
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Union

import numpy as np

from mempose.atomic import atomic_write

# Re-exported: callers of the bank take its strategies, modes and Gumbel clip from here or conventions.
from mempose.conventions import GUMBEL_EPS, MEMORY_MODES, MEMORY_STRATEGIES, MemoryMode, MemoryStrategy
from mempose.errors import MemPoseError

__all__ = [
    "FORMAT_VERSION",
    "GUMBEL_EPS",
    "MEMORY_MODES",
    "MEMORY_STRATEGIES",
    "MAX_BANK_ELEMENTS",
    "MemoryBank",
    "MemoryBankError",
    "bank_checksum",
    "choose_update_slot",
    "cosine_to_rows",
    "gumbel_from_uniform",
    "read_bank_archive",
]

FORMAT_VERSION = 1

PathLike = Union[str, "os.PathLike[str]"]
CategoryIndex = int | np.integer | np.ndarray | Sequence[int]


class MemoryBankError(ValueError, MemPoseError):
    """A memory bank could not be loaded or built; the message names the file (if any) and why."""

    def __init__(self, reason: str, path: PathLike | None = None) -> None:
        self.reason = reason
        self.path = None if path is None else os.fspath(path)
        super().__init__(reason if self.path is None else f"memory bank {self.path}: {reason}")


# --------------------------------------------------------------------------- rules


def gumbel_from_uniform(noise: np.ndarray) -> np.ndarray:
    """Gumbel(0, 1) samples ``-log(-log(u))`` from uniforms ``u`` (any shape), float64."""
    u = np.clip(np.asarray(noise).astype(np.float64), GUMBEL_EPS, 1.0 - GUMBEL_EPS)
    return -np.log(-np.log(u))


def cosine_to_rows(entry: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Cosine similarity (float64) between one entry (D,) and each of ``rows`` (L, D) -> (L,).

    Product and sum rather than matmul, like the torch twin, so every row is reduced the same way.
    """
    entry64 = np.asarray(entry).astype(np.float64)
    rows64 = np.asarray(rows).astype(np.float64)
    dots = (rows64 * entry64).sum(axis=-1)
    norms = np.sqrt((rows64 * rows64).sum(axis=-1)) * np.sqrt((entry64 * entry64).sum())
    return dots / np.maximum(norms, 1e-12)


def choose_update_slot(
    similarity: np.ndarray,
    noise_row: np.ndarray,
    strategy: MemoryStrategy,
    gumbel_scale: float = 0.1,
    topk: int = 4,
) -> int:
    """Row a merge strategy updates. ``similarity`` (L,) float64, ``noise_row`` (L,) uniforms."""
    if strategy == "merge":
        return int(np.argmax(similarity))  # first maximum wins
    if strategy == "merge_gumbel":
        return int(np.argmax(similarity + gumbel_scale * gumbel_from_uniform(noise_row)))
    if strategy == "merge_topk":
        k = min(int(topk), similarity.shape[0])
        # Negation is exact, so a stable ascending sort of -s is torch's stable descending sort of s.
        order = np.argsort(-similarity, kind="stable")[:k]
        pick = min(int(float(noise_row[0]) * k), k - 1)
        return int(order[pick])
    raise ValueError(f"not a merge strategy: {strategy!r}")


def bank_checksum(bank: np.ndarray, fill: np.ndarray, fifo_ptr: np.ndarray) -> str:
    """sha256 hex digest of the C-order little-endian bytes of bank (f4), fill and fifo_ptr (i8)."""
    digest = hashlib.sha256()
    for array, dtype in ((bank, "<f4"), (fill, "<i8"), (fifo_ptr, "<i8")):
        digest.update(np.ascontiguousarray(array, dtype=dtype).tobytes())
    return digest.hexdigest()


# --------------------------------------------------------------------------- validation helpers


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"unknown {name} {value!r}; choose from {choices}")
    return value


def _as_index_array(name: str, values: Any, shape: tuple[int, ...]) -> np.ndarray:
    array = np.asarray(values)
    if array.dtype.kind not in "iu":
        raise ValueError(f"{name} must hold integers, got dtype {array.dtype}")
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    return np.array(array, dtype=np.int64)  # own copy


# --------------------------------------------------------------------------- the bank


class MemoryBank:
    """Per-category memory buffer with MemPose's update rules, in NumPy.

    Args:
        bank: (K, L, D) floating array (stored as float32).
        fill: (K,) integers in [0, L], entries pushed per category.
        fifo_ptr: (K,) integers in [0, L), next slot the FIFO rule overwrites.
        strategy: ``merge``, ``merge_gumbel`` (paper default), ``merge_topk`` or ``fifo``.
        gumbel_scale: lambda of the Gumbel perturbation.
        topk: k of ``merge_topk`` (clamped to L).
        categories: optional K names, index c of the bank is ``categories[c]``.
        mode: ``frozen`` or ``update``, what :meth:`step` does.
        seed: seed of the ``np.random.Generator`` that draws noise when none is given.

    The arrays are copied: the bank owns its state.
    """

    def __init__(
        self,
        bank: np.ndarray,
        fill: np.ndarray,
        fifo_ptr: np.ndarray,
        strategy: MemoryStrategy = "merge_gumbel",
        gumbel_scale: float = 0.1,
        topk: int = 4,
        categories: Sequence[str] | None = None,
        mode: MemoryMode = "frozen",
        seed: int | None = None,
    ) -> None:
        bank_arr = np.asarray(bank)
        if bank_arr.ndim != 3 or bank_arr.dtype.kind != "f":
            raise ValueError(f"bank must be a floating (K, L, D) array, got {bank_arr.dtype} {bank_arr.shape}")
        num_categories, length, dim = bank_arr.shape
        if num_categories < 1 or length < 1 or dim < 1:
            raise ValueError(f"bank shape {bank_arr.shape} must have K, L, D >= 1")
        fill_arr = _as_index_array("fill", fill, (num_categories,))
        ptr_arr = _as_index_array("fifo_ptr", fifo_ptr, (num_categories,))
        if np.any(fill_arr < 0) or np.any(fill_arr > length):
            raise ValueError(f"fill {fill_arr.tolist()} must lie in [0, L={length}]")
        if np.any(ptr_arr < 0) or np.any(ptr_arr >= length):
            raise ValueError(f"fifo_ptr {ptr_arr.tolist()} must lie in [0, L={length})")
        if not np.all(np.isfinite(bank_arr)):
            raise ValueError("bank holds non-finite values")
        if int(topk) != topk or topk < 1:
            raise ValueError(f"topk must be a positive integer, got {topk!r}")
        if not math.isfinite(float(gumbel_scale)):
            raise ValueError(f"gumbel_scale must be finite, got {gumbel_scale!r}")
        names: tuple[str, ...] | None = None
        if categories is not None:
            names = tuple(str(name) for name in categories)
            if len(names) != num_categories:
                raise ValueError(f"{len(names)} category names for a bank of K={num_categories} categories")
            if len(set(names)) != len(names):
                raise ValueError(f"category names must be unique, got {list(names)}")

        self._bank = np.array(bank_arr, dtype=np.float32, order="C")
        self._fill = fill_arr
        self._fifo_ptr = ptr_arr
        self.strategy = _check_choice("memory strategy", strategy, MEMORY_STRATEGIES)
        self.gumbel_scale = float(gumbel_scale)
        self.topk = int(topk)
        self.categories = names
        self._mode = _check_choice("memory mode", mode, MEMORY_MODES)
        self._rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ construction
    @classmethod
    def empty(cls, num_categories: int, length: int, dim: int, **kwargs: Any) -> MemoryBank:
        """A bank at the start of warm-up: zeros, ``fill = fifo_ptr = 0``. kwargs go to the constructor."""
        return cls(
            np.zeros((num_categories, length, dim), dtype=np.float32),
            np.zeros(num_categories, dtype=np.int64),
            np.zeros(num_categories, dtype=np.int64),
            **kwargs,
        )

    @classmethod
    def from_torch_state(
        cls,
        state: Mapping[str, Any],
        prefix: str = "memory.",
        *,
        strategy: MemoryStrategy,
        gumbel_scale: float = 0.1,
        topk: int = 4,
        categories: Sequence[str] | None = None,
        mode: MemoryMode = "frozen",
        seed: int | None = None,
    ) -> MemoryBank:
        """Build a bank from the NumPy arrays of a torch state dict (``{k: v.numpy()}``).

        Reads ``prefix + "bank"``, ``"fill"`` and ``"fifo_ptr"``. The strategy is not in the state
        dict, so it must be given: it has to match the training config.
        """
        arrays = {}
        for name in ("bank", "fill", "fifo_ptr"):
            key = prefix + name
            if key not in state:
                raise MemoryBankError(f"state dict has no {key!r} (is the prefix {prefix!r} right?)")
            arrays[name] = np.asarray(state[key])
        try:
            return cls(arrays["bank"], arrays["fill"], arrays["fifo_ptr"], strategy=strategy,
                       gumbel_scale=gumbel_scale, topk=topk, categories=categories, mode=mode, seed=seed)
        except MemoryBankError:
            raise
        except ValueError as err:
            raise MemoryBankError(f"invalid memory state: {err}") from err

    def copy(self) -> MemoryBank:
        """Independent copy: same buffers, settings and generator state (so the same future noise)."""
        other = MemoryBank(self._bank, self._fill, self._fifo_ptr, strategy=self.strategy,
                           gumbel_scale=self.gumbel_scale, topk=self.topk, categories=self.categories,
                           mode=self._mode)
        other._rng = _copy.deepcopy(self._rng)
        return other

    # ------------------------------------------------------------------ properties
    @property
    def num_categories(self) -> int:
        """K."""
        return self._bank.shape[0]

    @property
    def length(self) -> int:
        """L, entries per category."""
        return self._bank.shape[1]

    @property
    def dim(self) -> int:
        """D, width of one entry."""
        return self._bank.shape[2]

    @property
    def shape(self) -> tuple[int, int, int]:
        """(K, L, D)."""
        return tuple(self._bank.shape)  # type: ignore[return-value]

    @property
    def mode(self) -> MemoryMode:
        """``frozen`` (``step`` never changes the bank) or ``update`` (``step`` updates, then reads)."""
        return self._mode

    @mode.setter
    def mode(self, value: MemoryMode) -> None:
        self._mode = _check_choice("memory mode", value, MEMORY_MODES)

    def warm(self) -> np.ndarray:
        """(K,) bool: categories whose buffer is full (update rules and read are on)."""
        return self._fill >= self.length

    def state(self) -> dict[str, np.ndarray]:
        """Copies of the buffers: ``bank`` (K, L, D) float32, ``fill`` and ``fifo_ptr`` (K,) int64."""
        return {"bank": self._bank.copy(), "fill": self._fill.copy(), "fifo_ptr": self._fifo_ptr.copy()}

    def __repr__(self) -> str:
        return (f"MemoryBank(shape={self.shape}, strategy={self.strategy!r}, mode={self._mode!r}, "
                f"warm={int(self.warm().sum())}/{self.num_categories})")

    # ------------------------------------------------------------------ read
    def _check_categories(self, categories: Any) -> np.ndarray:
        cats = np.asarray(categories)
        if cats.ndim != 1 or (cats.size and cats.dtype.kind not in "iu"):
            raise ValueError(f"categories must be a (B,) integer array, got {cats.dtype} {cats.shape}")
        cats = cats.astype(np.int64)
        bad = (cats < 0) | (cats >= self.num_categories)
        if np.any(bad):
            raise ValueError(f"category index {int(cats[bad][0])} outside [0, {self.num_categories})")
        return cats

    def rows(self, category: CategoryIndex) -> np.ndarray:
        """Bank rows to feed ``memory_read.onnx``: an int -> (L, D), a (B,) array -> (B, L, D).

        Always a fresh C-contiguous float32 copy, so the caller cannot alter the bank through it.
        """
        if isinstance(category, (int, np.integer)) and not isinstance(category, bool):
            index = int(category)
            if not 0 <= index < self.num_categories:
                raise ValueError(f"category index {index} outside [0, {self.num_categories})")
            return self._bank[index].copy()
        cats = self._check_categories(category)
        return np.ascontiguousarray(self._bank[cats])

    # ------------------------------------------------------------------ update
    def new_noise(self, batch: int) -> np.ndarray:
        """(B, L) float32 uniforms in [0, 1) from the bank's generator."""
        return self._rng.random((batch, self.length), dtype=np.float32)

    def update(self, categories: np.ndarray, entries: np.ndarray, noise: np.ndarray | None = None) -> None:
        """Apply a batch of entries in batch order (whatever :attr:`mode` says).

        Args:
            categories: (B,) integer category index of each entry.
            entries: (B, D) memory entries; rounded to float32 (what the encoder graph outputs).
                Non-finite entries are refused: one NaN would poison its category for good.
            noise: (B, L) uniforms in (0, 1), cast to float32; drawn from the generator when None.

        Everything is checked before anything is written, and the new state is committed at the
        end, so a refused call leaves the bank as it was.
        """
        cats = self._check_categories(categories)
        batch = cats.shape[0]
        entries32 = np.asarray(entries)
        if entries32.shape != (batch, self.dim):
            raise ValueError(f"entries must be (B, D) = ({batch}, {self.dim}), got {entries32.shape}")
        entries32 = entries32.astype(np.float32)
        if not np.all(np.isfinite(entries32)):
            raise ValueError("entries hold non-finite values")
        if noise is None:
            noise32 = self.new_noise(batch)
        else:
            noise32 = np.asarray(noise)
            if noise32.shape != (batch, self.length):
                raise ValueError(f"noise must be (B, L) = ({batch}, {self.length}), got {noise32.shape}")
            noise32 = noise32.astype(np.float32)

        bank = self._bank.copy()
        fill = self._fill.copy()
        ptr = self._fifo_ptr.copy()
        for b in range(batch):
            cat = int(cats[b])
            entry = entries32[b]
            if fill[cat] < self.length:  # warm-up: push into the next free slot
                bank[cat, fill[cat]] = entry
                fill[cat] += 1
            elif self.strategy == "fifo":
                bank[cat, ptr[cat]] = entry
                ptr[cat] = (ptr[cat] + 1) % self.length
            else:
                similarity = cosine_to_rows(entry, bank[cat])
                slot = choose_update_slot(similarity, noise32[b], self.strategy, self.gumbel_scale, self.topk)
                bank[cat, slot] = np.float32(0.5) * (bank[cat, slot] + entry)
        self._bank, self._fill, self._fifo_ptr = bank, fill, ptr

    def step(
        self, categories: np.ndarray, entries: np.ndarray, noise: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """One runtime frame: update if :attr:`mode` is ``update`` (frozen draws no noise), then read.

        Args:
            categories: (B,) integer category indices. entries: (B, D). noise: (B, L) or None.

        Returns:
            rows (B, L, D) float32 for ``memory_read.onnx`` (after this frame's update) and
            warm (B,) bool; where warm is False the caller keeps F_global instead of the read.
        """
        cats = self._check_categories(categories)
        if self._mode == "update":
            self.update(cats, entries, noise)
        else:
            entries_arr = np.asarray(entries)
            if entries_arr.shape != (cats.shape[0], self.dim):
                raise ValueError(f"entries must be (B, D) = ({cats.shape[0]}, {self.dim}), got {entries_arr.shape}")
        return self.rows(cats), self.warm()[cats]

    # ------------------------------------------------------------------ persistence
    def metadata(self) -> dict[str, Any]:
        """The JSON metadata :meth:`save` writes (including the checksum of the current buffers)."""
        return {
            "format_version": FORMAT_VERSION,
            "strategy": self.strategy,
            "gumbel_scale": self.gumbel_scale,
            "topk": self.topk,
            "categories": None if self.categories is None else list(self.categories),
            "shape": list(self.shape),
            "sha256": bank_checksum(self._bank, self._fill, self._fifo_ptr),
        }

    def save(self, path: PathLike) -> None:
        """Write the bank to ``path`` (``.npz``) atomically.

        The archive goes to a temporary file in the same directory, is flushed and fsynced, then
        renamed over ``path`` with ``os.replace``: a reader sees the old file or the new one, never
        a partial one, and if anything fails the old file stays as it was and the temporary file is
        removed.
        """
        meta_json = json.dumps(self.metadata(), sort_keys=True)

        def write(handle) -> None:
            # A file object, not a name: np.savez would append ".npz" to a name.
            np.savez(handle, bank=self._bank, fill=self._fill, fifo_ptr=self._fifo_ptr, metadata=np.array(meta_json))

        atomic_write(path, write, clean_stale=True)  # a killed earlier save's temp file goes too

    @classmethod
    def load(
        cls,
        path: PathLike,
        expected_shape: tuple[int, int, int] | None = None,
        expected_categories: Sequence[str] | None = None,
        *,
        mode: MemoryMode = "frozen",
        seed: int | None = None,
    ) -> MemoryBank:
        """Read a bank written by :meth:`save`, verifying everything; failures raise MemoryBankError.

        Checks: the file exists and is an npz archive that reads back whole, each member's dtype,
        shape and size checked from its ``.npy`` header before it is read (:data:`MAX_BANK_ELEMENTS`,
        ``expected_shape``), so a small archive that claims a huge array costs nothing; the format version;
        the arrays' dtypes and shapes against the metadata; the sha256 checksum; fill in [0, L]
        and fifo_ptr in [0, L); ``expected_shape`` (K, L, D) and ``expected_categories`` (names in
        index order) when given, typically from the export manifest.
        """
        source = Path(path)
        if not source.exists():
            raise MemoryBankError("missing file", source)
        if not source.is_file():
            raise MemoryBankError("not a regular file", source)
        arrays = read_bank_archive(source, expected_shape)

        try:
            meta = json.loads(str(arrays["metadata"][()]))
        except (ValueError, TypeError) as err:
            raise MemoryBankError(f"metadata is not valid JSON ({err})", source) from err
        if not isinstance(meta, dict):
            raise MemoryBankError("metadata is not a JSON object", source)
        version = meta.get("format_version")
        if version != FORMAT_VERSION:
            raise MemoryBankError(f"unsupported format version {version!r} (this reader knows {FORMAT_VERSION})",
                                  source)
        missing = [key for key in ("strategy", "gumbel_scale", "topk", "categories", "shape", "sha256")
                   if key not in meta]
        if missing:
            raise MemoryBankError(f"metadata lacks {missing}", source)

        bank, fill, ptr = arrays["bank"], arrays["fill"], arrays["fifo_ptr"]
        for name, array, dtype, ndim in (("bank", bank, np.float32, 3), ("fill", fill, np.int64, 1),
                                         ("fifo_ptr", ptr, np.int64, 1)):
            if array.dtype != dtype or array.ndim != ndim:
                raise MemoryBankError(f"{name} is {array.dtype} {array.shape}, expected {np.dtype(dtype)} "
                                      f"with {ndim} dimensions", source)
        shape = tuple(bank.shape)
        meta_shape = meta["shape"]
        if not (isinstance(meta_shape, list) and len(meta_shape) == 3) or tuple(meta_shape) != shape:
            raise MemoryBankError(f"bank {shape} does not match its metadata shape {meta_shape}", source)
        if fill.shape != shape[:1] or ptr.shape != shape[:1]:
            raise MemoryBankError(f"fill {fill.shape} and fifo_ptr {ptr.shape} must both be ({shape[0]},)", source)
        if bank_checksum(bank, fill, ptr) != meta["sha256"]:
            raise MemoryBankError("checksum mismatch: the arrays are not the ones that were saved", source)
        length = shape[1]
        if np.any(fill < 0) or np.any(fill > length):
            raise MemoryBankError(f"fill {fill.tolist()} outside [0, L={length}]", source)
        if np.any(ptr < 0) or np.any(ptr >= length):
            raise MemoryBankError(f"fifo_ptr {ptr.tolist()} outside [0, L={length})", source)

        if expected_shape is not None and shape != tuple(int(s) for s in expected_shape):
            raise MemoryBankError(f"bank {shape} does not match the manifest's {tuple(expected_shape)}", source)
        stored = meta["categories"]
        if expected_categories is not None:
            wanted = [str(name) for name in expected_categories]
            if stored is None:
                raise MemoryBankError(f"file stores no category names, the manifest expects {wanted}", source)
            if list(stored) != wanted:
                unknown = [name for name in stored if name not in wanted]
                absent = [name for name in wanted if name not in stored]
                raise MemoryBankError(f"categories {list(stored)} do not match the manifest's {wanted} "
                                      f"(unknown: {unknown}, missing: {absent})", source)
        try:
            return cls(bank, fill, ptr, strategy=meta["strategy"], gumbel_scale=meta["gumbel_scale"],
                       topk=meta["topk"], categories=stored, mode=mode, seed=seed)
        except (ValueError, TypeError) as err:
            raise MemoryBankError(f"invalid contents: {err}", source) from err


# Bounds checked from each member's .npy header before anything is read: 2**24 float32 elements (64 MiB)
# is 110x the largest preset's bank (vits14: 6 x 96 x 256); the metadata JSON is a few hundred bytes.
MAX_BANK_ELEMENTS = 2**24
MAX_METADATA_BYTES = 2**20
_MEMBERS = ("bank", "fill", "fifo_ptr", "metadata")


def _member_header(archive: zipfile.ZipFile, key: str, source: Path) -> tuple[np.dtype, tuple[int, ...], bool]:
    """dtype, shape, fortran order of ``<key>.npy`` from its header; its stored size must match them."""
    info = archive.getinfo(f"{key}.npy")
    with archive.open(info) as member:
        version = np.lib.format.read_magic(member)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(member)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(member)
        else:
            raise MemoryBankError(f"member {key}.npy has .npy format version {version}, not 1.0 or 2.0", source)
        header_bytes = member.tell()
    if dtype.hasobject:
        raise MemoryBankError(f"member {key}.npy holds Python objects", source)
    implied = header_bytes + math.prod(shape) * dtype.itemsize
    if info.file_size != implied:
        raise MemoryBankError(f"member {key}.npy is {info.file_size} bytes uncompressed but its header "
                              f"({dtype} {shape}) implies {implied}", source)
    return dtype, shape, fortran


def _check_member_headers(archive: zipfile.ZipFile, source: Path,
                          expected_shape: tuple[int, int, int] | None) -> None:
    """Dtypes and shapes of the bank archive's members, from their headers, before any data is read."""
    headers = {key: _member_header(archive, key, source) for key in _MEMBERS}
    for name, dtype, ndim in (("bank", np.float32, 3), ("fill", np.int64, 1), ("fifo_ptr", np.int64, 1)):
        found, shape, _ = headers[name]
        if found != dtype or len(shape) != ndim:
            raise MemoryBankError(f"{name} is {found} {shape}, expected {np.dtype(dtype)} with {ndim} dimensions",
                                  source)
    shape = headers["bank"][1]
    if expected_shape is not None and shape != tuple(int(s) for s in expected_shape):
        raise MemoryBankError(f"bank {shape} does not match the manifest's {tuple(expected_shape)}", source)
    if math.prod(shape) > MAX_BANK_ELEMENTS:
        raise MemoryBankError(f"bank {shape} has {math.prod(shape)} elements, above the {MAX_BANK_ELEMENTS} a "
                              f"memory bank may have", source)
    if headers["fill"][1] != shape[:1] or headers["fifo_ptr"][1] != shape[:1]:
        raise MemoryBankError(f"fill {headers['fill'][1]} and fifo_ptr {headers['fifo_ptr'][1]} must both be "
                              f"({shape[0]},)", source)
    meta_dtype, meta_shape, _ = headers["metadata"]
    meta_bytes = math.prod(meta_shape) * meta_dtype.itemsize
    if meta_dtype.kind != "U" or meta_shape != () or meta_bytes > MAX_METADATA_BYTES:
        raise MemoryBankError(f"metadata is {meta_dtype} {meta_shape} ({meta_bytes} bytes), expected one string "
                              f"of at most {MAX_METADATA_BYTES} bytes", source)


def read_bank_archive(path: PathLike, expected_shape: tuple[int, int, int] | None = None) -> dict[str, np.ndarray]:
    """bank, fill, fifo_ptr and metadata of an archive :meth:`MemoryBank.save` wrote, each read only after
    its ``.npy`` header passed the checks (dtype, shape, :data:`MAX_BANK_ELEMENTS`, ``expected_shape``,
    :data:`MAX_METADATA_BYTES`, stored size): memory is bounded by those whatever the archive claims.
    The contents (checksum, ranges) are :meth:`MemoryBank.load`'s to check. Any failure raises
    MemoryBankError."""
    source = Path(path)
    if not zipfile.is_zipfile(source):
        with open(source, "rb") as handle:
            single = handle.read(len(np.lib.format.MAGIC_PREFIX)) == np.lib.format.MAGIC_PREFIX
        raise MemoryBankError("not an npz archive (a single .npy array?)" if single else
                              "not a readable npz archive (truncated or corrupt?): not a zip file", source)
    try:
        archive = zipfile.ZipFile(source)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
        raise MemoryBankError(f"not a readable npz archive (truncated or corrupt?): {type(err).__name__}: {err}",
                              source) from err
    with archive:
        names = archive.namelist()
        for key in _MEMBERS:
            if f"{key}.npy" not in names:
                raise MemoryBankError(f"not a memory bank archive: no array {key!r} "
                                      f"(has {[n[:-4] for n in names if n.endswith('.npy')]})", source)
        try:
            _check_member_headers(archive, source, expected_shape)
            arrays = {}
            for key in _MEMBERS:
                with archive.open(f"{key}.npy") as member:
                    # A damaged member only shows up (CRC, short read) when read.
                    arrays[key] = np.lib.format.read_array(member, allow_pickle=False)
            return arrays
        except MemoryBankError:
            raise
        except Exception as err:  # zip and .npy damage raise many kinds (BadZipFile, ValueError, EOFError ...)
            raise MemoryBankError(f"corrupt npz archive (truncated or damaged?): {type(err).__name__}: {err}",
                                  source) from err
