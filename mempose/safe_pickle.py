"""Data pickles that never run code: the one loader for ``_label.pkl``, ``results_*.pkl`` and eval results.

``pickle.load`` calls whatever a file names (``os.system``, ``builtins.eval``, ...). The NOCS data
formats hold only containers, numbers, strings and NumPy arrays, so :func:`load_data_pickle`
admits exactly what those need and refuses anything else with the file and the reason:

* containers and scalars, which pickle builds without naming a global (dict, list, tuple, str,
  bytes, int, float, bool, None; set / frozenset / complex are named globals and admitted);
* NumPy arrays, scalars and dtypes as NumPy 1.x / 2.x and Python 2 / 3 write them
  (``numpy[._]core.multiarray._reconstruct`` + ``numpy.ndarray`` + ``numpy.dtype`` with the
  array's state, ``multiarray.scalar``, protocol 5's ``numpy[._]core.numeric._frombuffer``,
  protocol 2's ``_codecs.encode(text, "latin1")`` for bytes, ``copyreg._reconstructor`` of an
  ndarray); Python 2 names (``__builtin__``, ``copy_reg``) are mapped as pickle maps them.

NumPy objects are not handed to NumPy's own ``__setstate__`` with the file's state: NumPy trusts
it (a dtype's state may set the "holds objects" flag on raw bytes; an object array whose list is
shorter than its shape crashes the interpreter). The loader builds them itself from checked
parts: dtypes only of the kinds bool, int, uint, float, complex, bytes, str and (plain) object,
without fields or sub-arrays; arrays whose data is exactly as long as the shape says (object
arrays: a list of exactly that many items, each loaded under the same rules). Strings are decoded
as latin1, which Python 2 pickles of NumPy arrays need (the NOCS tools date from then).

Memory: a file above ``max_bytes`` (default :data:`MAX_DATA_PICKLE_BYTES`) is refused before it
is read, and no admitted call allocates more than the file holds (an empty array is all
``_reconstruct`` may build, ``bytes()`` takes no size, array data comes from the file), so a load
costs a small multiple of the file's size (its strings, their bytes, the arrays) at most.

:func:`scan_data_pickle` checks the globals a file names without building anything (it walks
the opcodes and skips over the payloads), e.g. while discovering hundreds of segmentation files.
"""
from __future__ import annotations

import _compat_pickle
import codecs
import io
import math
import os
import pickle
import pickletools
import struct
from collections.abc import Callable
from typing import Any, BinaryIO, NamedTuple

import numpy as np

from mempose.errors import MemPoseError

__all__ = ["MAX_DATA_PICKLE_BYTES", "DataPickleError", "PickleScan", "load_data_pickle", "scan_data_pickle"]

# A REAL275 results pickle (480x640 bool masks of ~10 detections) is about 3 MB, a label pickle a few
# KB; 256 MiB leaves room for 80 full-HD masks while keeping a load (about 2x the file) well bounded.
MAX_DATA_PICKLE_BYTES = 256 * 2**20

_NEVER_NEEDED = "which a data file never needs (it may hold only containers, numbers, strings and NumPy arrays)"
_DTYPE_KINDS = "biufcSUO"  # bool, int, uint, float, complex, bytes, str, object
_LATIN1_NAMES = {"latin1", "latin-1", "latin_1", "iso-8859-1", "iso8859-1", "l1"}


class DataPickleError(ValueError, MemPoseError):
    """A data pickle was refused or could not be read; the message names the file and the reason.

    ``refused`` tells a refusal (``"<file>: refused to load the <what>: <reason>"``) from a file that
    cannot be read or unpickled (``"<file>: cannot unpickle the <what> (<reason>)"``); ``path`` and
    ``reason`` let a caller word its own message.
    """

    def __init__(self, path: str, what: str, reason: str, refused: bool) -> None:
        self.path, self.what, self.reason, self.refused = path, what, reason, refused
        message = f"refused to load the {what}: {reason}" if refused else f"cannot unpickle the {what} ({reason})"
        super().__init__(f"{path}: {message}")


class _Refused(Exception):
    """Raised inside the unpickler; :func:`load_data_pickle` turns it into a DataPickleError."""


# ------------------------------------------------------------------------- what a file may name
# Each admitted global is an object without an instance dict whose ``__setstate__`` refuses (the
# pending dtype / array ones build from checked parts): pickle's BUILD opcode, which may follow any
# object, can then change nothing.
class _Admitted:
    __slots__ = ()
    __hash__ = None  # type: ignore[assignment]  # never a dict key or set member

    def __setstate__(self, state: Any) -> None:
        raise _Refused(f"pickle tries to change {type(self).__name__.lstrip('_')}, {_NEVER_NEEDED}")


class _NdarrayClass(_Admitted):
    """Stands for ``numpy.ndarray``: only ever an argument of ``_reconstruct``."""

    __slots__ = ()

    def __call__(self, *args: Any) -> None:
        raise _Refused("pickle calls numpy.ndarray itself (it would allocate whatever shape the file names)")



class _PendingDtype(_Admitted):
    """A dtype named by the file; built from checked parts when its state arrives (BUILD)."""

    __slots__ = ("spec", "dtype")

    def __init__(self, spec: Any) -> None:
        self.spec = spec
        self.dtype = _plain_dtype(spec)

    def __setstate__(self, state: Any) -> None:
        # NumPy's state: (version, byte order, subarray, names, fields, elsize, alignment, flags[, metadata]).
        if not (isinstance(state, tuple) and len(state) >= 8 and state[0] in (3, 4)):
            raise _Refused(f"dtype {self.spec!r} has a state NumPy never writes")
        order, subarray, names, fields, elsize = state[1:6]
        if subarray is not None or names is not None or fields is not None:
            raise _Refused(f"dtype {self.spec!r} with fields or sub-arrays (only plain dtypes are loaded)")
        if order not in ("<", ">", "|", "="):
            raise _Refused(f"dtype {self.spec!r} has byte order {order!r}")
        if elsize not in (-1, self.dtype.itemsize):
            raise _Refused(f"dtype {self.spec!r}: its state says {elsize} bytes per item, not {self.dtype.itemsize}")
        self.dtype = self.dtype.newbyteorder(order) if order in "<>" else self.dtype


class _PendingArray(_Admitted):
    """An ndarray named by the file; built from checked parts when its state arrives (BUILD)."""

    __slots__ = ("array",)

    def __init__(self) -> None:
        self.array = np.empty((0,), np.int8)  # what NumPy's _reconstruct(ndarray, (0,), b'b') returns

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 5:
            state = state[1:]  # (version, shape, dtype, fortran, data); old NumPy wrote the last four
        if not (isinstance(state, tuple) and len(state) == 4):
            raise _Refused("an ndarray with a state NumPy never writes")
        shape, dtype, fortran, data = state
        dtype = _dtype_of(dtype)
        count = _element_count(shape)
        if dtype.hasobject:
            if not isinstance(data, list) or len(data) != count:
                got = f"a list of {len(data)}" if isinstance(data, list) else type(data).__name__
                raise _Refused(f"an object array of shape {shape} with {got} items")
            data = [_finish(item, {}) for item in data]
        else:
            data = _as_bytes(data)
            if len(data) != count * dtype.itemsize:
                raise _Refused(f"an array of shape {shape} and dtype {dtype} with {len(data)} bytes of data "
                               f"(it needs {count * dtype.itemsize})")
        array = _NUMPY_RECONSTRUCT(np.ndarray, (0,), b"b")
        array.__setstate__((shape, dtype, bool(fortran), data))  # checked parts only
        self.array = array


class _Reconstruct(_Admitted):
    __slots__ = ()

    def __call__(self, cls: Any, shape: Any, spec: Any) -> _PendingArray:
        if not isinstance(cls, _NdarrayClass):
            raise _Refused(f"_reconstruct of {type(cls).__name__} (only numpy.ndarray is loaded)")
        if _element_count(shape) != 0:
            raise _Refused(f"_reconstruct of a non-empty shape {shape} (NumPy writes (0,))")
        return _PendingArray()


class _Reconstructor(_Admitted):
    """``copyreg._reconstructor`` of an ndarray, as an old pickle of an ndarray subclass writes it."""

    __slots__ = ()


    def __call__(self, cls: Any, base: Any, state: Any) -> _PendingArray:
        if not isinstance(cls, _NdarrayClass) or not isinstance(base, _NdarrayClass):
            raise _Refused("copyreg._reconstructor of anything but numpy.ndarray")
        return _Reconstruct()(cls, state, b"b")


class _Dtype(_Admitted):
    __slots__ = ()

    def __call__(self, spec: Any, align: Any = False, copy: Any = True) -> _PendingDtype:
        return _PendingDtype(spec)


class _Scalar(_Admitted):
    __slots__ = ()

    def __call__(self, dtype: Any, data: Any = None) -> Any:
        dtype = _dtype_of(dtype)
        if dtype.hasobject:
            return _finish(data, {})  # what NumPy returns for an object scalar: the object itself
        data = _as_bytes(data)
        if len(data) != dtype.itemsize:
            raise _Refused(f"a {dtype} scalar with {len(data)} bytes of data")
        return _NUMPY_SCALAR(dtype, data)


class _FromBuffer(_Admitted):
    """Protocol 5's in-band arrays: ``_frombuffer(buffer, dtype, shape, order[, axis_order])``."""

    __slots__ = ()


    def __call__(self, buffer: Any, dtype: Any, shape: Any, order: Any, axis_order: Any = None) -> np.ndarray:
        dtype = _dtype_of(dtype)
        count = _element_count(shape)
        if dtype.hasobject or not isinstance(buffer, (bytes, bytearray)):
            raise _Refused(f"_frombuffer of {type(buffer).__name__} as {dtype}")
        if len(buffer) != count * dtype.itemsize or order not in ("C", "F", "A", "K"):
            raise _Refused(f"_frombuffer of {len(buffer)} bytes as shape {shape} {dtype} order {order!r}")
        if axis_order is not None and sorted(axis_order) != list(range(len(shape))):
            raise _Refused(f"_frombuffer with axis order {axis_order!r} for shape {shape}")
        return _NUMPY_FROMBUFFER(buffer, dtype, shape, order, axis_order)


class _Latin1Encode(_Admitted):
    """``_codecs.encode(text, "latin1")``: how Python 3 writes bytes in protocol 2 (other codecs refused)."""

    __slots__ = ()


    def __call__(self, text: Any, encoding: Any = "utf-8") -> bytes:
        if not isinstance(text, str) or not isinstance(encoding, str) or encoding.lower() not in _LATIN1_NAMES:
            raise _Refused(f"_codecs.encode with codec {encoding!r} (only latin1 is loaded)")
        return codecs.latin_1_encode(text)[0]


class _EmptyBytes(_Admitted):
    """``bytes()``: how protocols 0-2 write ``b""`` (with an argument it would allocate that many bytes)."""

    __slots__ = ()

    def __call__(self, *args: Any) -> bytes:
        if args:
            raise _Refused(f"bytes() with arguments {args[:1]!r}..., {_NEVER_NEEDED}")
        return b""


class _Builtin(_Admitted):
    """set / frozenset / complex of plain values (their arguments were loaded under these rules)."""

    __slots__ = ("make",)

    def __init__(self, make: Callable[..., Any]) -> None:
        self.make = make

    def __call__(self, *args: Any) -> Any:
        return self.make(*args)


def _numpy_attr(modules: tuple[str, ...], name: str) -> Any:
    for module in modules:
        try:
            return getattr(__import__(module, fromlist=[name]), name)
        except (ImportError, AttributeError):
            continue
    raise ImportError(f"NumPy has no {name} in {modules}")


_NUMPY_RECONSTRUCT = _numpy_attr(("numpy._core.multiarray", "numpy.core.multiarray"), "_reconstruct")
_NUMPY_SCALAR = _numpy_attr(("numpy._core.multiarray", "numpy.core.multiarray"), "scalar")
_NUMPY_FROMBUFFER = _numpy_attr(("numpy._core.numeric", "numpy.core.numeric"), "_frombuffer")

_MULTIARRAY = ("numpy.core.multiarray", "numpy._core.multiarray")
_NUMERIC = ("numpy.core.numeric", "numpy._core.numeric")
_NDARRAY = _NdarrayClass()
# The one list of globals a data pickle may name (after Python 2 names are mapped).
_ADMITTED: dict[tuple[str, str], _Admitted] = {
    **{(module, "_reconstruct"): _Reconstruct() for module in _MULTIARRAY},
    **{(module, "scalar"): _Scalar() for module in _MULTIARRAY},
    **{(module, "_frombuffer"): _FromBuffer() for module in _NUMERIC},
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _Dtype(),
    ("_codecs", "encode"): _Latin1Encode(),
    ("copyreg", "_reconstructor"): _Reconstructor(),
    ("builtins", "bytes"): _EmptyBytes(),
    ("builtins", "set"): _Builtin(set),
    ("builtins", "frozenset"): _Builtin(frozenset),
    ("builtins", "complex"): _Builtin(complex),
}


def _python3_name(module: str, name: str) -> tuple[str, str]:
    """The Python 3 name of a Python 2 global, mapped as ``pickle`` maps it (``__builtin__.set`` -> builtins)."""
    if (module, name) in _compat_pickle.NAME_MAPPING:
        return _compat_pickle.NAME_MAPPING[(module, name)]
    return _compat_pickle.IMPORT_MAPPING.get(module, module), name


def _admitted(module: Any, name: Any) -> _Admitted:
    if not isinstance(module, str) or not isinstance(name, str):
        raise _Refused(f"pickle names a global by {type(module).__name__} / {type(name).__name__}, {_NEVER_NEEDED}")
    module, name = _python3_name(module, name)
    found = _ADMITTED.get((module, name))
    if found is None:
        raise _Refused(f"pickle wants to call {module}.{name}, {_NEVER_NEEDED}")
    return found


# ------------------------------------------------------------------------------- checked parts
def _plain_dtype(spec: Any) -> np.dtype:
    if isinstance(spec, bytes):
        spec = spec.decode("latin1")
    if not isinstance(spec, str):
        raise _Refused(f"a dtype given as {type(spec).__name__} (NumPy writes a type string such as 'f4')")
    try:
        dtype = np.dtype(spec)
    except (TypeError, ValueError) as exc:
        raise _Refused(f"dtype {spec!r} ({exc})") from None
    if dtype.kind not in _DTYPE_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise _Refused(f"dtype {spec!r} (only plain bool, int, float, complex, bytes, str and object dtypes)")
    return dtype


def _dtype_of(value: Any) -> np.dtype:
    if isinstance(value, _PendingDtype):
        return value.dtype
    raise _Refused(f"an array whose dtype is a {type(value).__name__}")


def _element_count(shape: Any) -> int:
    if not isinstance(shape, tuple) or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0
                                               for n in shape):
        raise _Refused(f"an array shape {shape!r} (NumPy writes a tuple of non-negative ints)")
    return math.prod(shape)


def _as_bytes(data: Any) -> bytes:
    if isinstance(data, str):  # a Python 2 str, decoded as latin1
        return codecs.latin_1_encode(data)[0]
    if isinstance(data, (bytes, bytearray)):
        return bytes(data)
    raise _Refused(f"array data given as {type(data).__name__}")


def _finish(value: Any, done: dict[int, Any]) -> Any:
    """``value`` with every pending dtype / array replaced by the real one (shared objects stay shared)."""
    key = id(value)
    if key in done:
        return done[key]
    if isinstance(value, _PendingArray):
        result = value.array
    elif isinstance(value, _PendingDtype):
        result = value.dtype
    elif isinstance(value, _Admitted):
        raise _Refused(f"a bare {type(value).__name__.lstrip('_')} global in the data")
    elif type(value) is list:
        done[key] = value
        value[:] = [_finish(item, done) for item in value]
        return value
    elif type(value) is dict:
        done[key] = value
        for name, item in value.items():
            value[name] = _finish(item, done)
        return value
    elif type(value) is tuple:
        result = tuple(_finish(item, done) for item in value)
    else:
        result = value  # str, bytes, numbers, None, sets (their members are hashable: never pending), NumPy
    done[key] = result
    return result


class _DataUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        return _admitted(module, name)

    def persistent_load(self, pid: Any) -> Any:
        raise _Refused("pickle asks for a persistent object, " + _NEVER_NEEDED)


# ------------------------------------------------------------------------------------ loading
def _label(source: Any) -> str:
    return os.fspath(source) if isinstance(source, (str, os.PathLike)) else getattr(source, "name", "<pickle>")


def _size_check(size: int, name: str, what: str, max_bytes: int) -> None:
    if size > max_bytes:
        raise DataPickleError(name, what, f"the file has {size} bytes, above the {max_bytes}-byte cap for data "
                                          f"pickles (pass max_bytes to raise it)", refused=True)


def load_data_pickle(source: str | os.PathLike | BinaryIO, what: str = "data pickle",
                     max_bytes: int = MAX_DATA_PICKLE_BYTES) -> Any:
    """Load a data pickle (a path or a binary file) under the rules of the module docstring.

    Args:
        source: the file.
        what: what the file is, for messages ("label", "segmentation results").
        max_bytes: files larger than this are refused before they are read.

    Raises:
        DataPickleError: ``"<file>: refused to load the <what>: <reason>"`` for anything outside the
            rules, ``"<file>: cannot unpickle the <what> (<error>)"`` for a damaged file.
    """
    name = _label(source)
    try:
        if isinstance(source, (str, os.PathLike)):
            with open(source, "rb") as handle:
                _size_check(os.fstat(handle.fileno()).st_size, name, what, max_bytes)
                return _load(handle, name, what)
        if source.seekable():
            start = source.tell()
            _size_check(source.seek(0, io.SEEK_END) - start, name, what, max_bytes)
            source.seek(start)
            return _load(source, name, what)
        data = source.read(max_bytes + 1)
        _size_check(len(data), name, what, max_bytes)
        return _load(io.BytesIO(data), name, what)
    except OSError as exc:
        raise DataPickleError(name, what, f"{type(exc).__name__}: {exc}", refused=False) from None


def _load(handle: BinaryIO, name: str, what: str) -> Any:
    try:
        return _finish(_DataUnpickler(handle, encoding="latin1").load(), {})
    except _Refused as exc:
        raise DataPickleError(name, what, str(exc), refused=True) from None
    except RecursionError:
        raise DataPickleError(name, what, "nested too deeply for a data file", refused=True) from None
    except MemoryError:
        raise DataPickleError(name, what, "it needs more memory than there is", refused=True) from None
    except Exception as exc:  # corrupt input raises many types (UnpicklingError, EOFError, TypeError, ...)
        raise DataPickleError(name, what, f"{type(exc).__name__}: {exc}", refused=False) from None


# ------------------------------------------------------------------------------- opcode scan
_STRING_OPS = {"STRING", "BINSTRING", "SHORT_BINSTRING", "UNICODE", "BINUNICODE", "SHORT_BINUNICODE",
               "BINUNICODE8", "BINBYTES", "SHORT_BINBYTES", "BINBYTES8"}
_MEMO_PUT_OPS = {"PUT", "BINPUT", "LONG_BINPUT"}
_MEMO_GET_OPS = {"GET", "BINGET", "LONG_BINGET"}
_LENGTH_PREFIX = {pickletools.TAKEN_FROM_ARGUMENT1: ("<B", 1), pickletools.TAKEN_FROM_ARGUMENT4: ("<i", 4),
                  pickletools.TAKEN_FROM_ARGUMENT4U: ("<I", 4), pickletools.TAKEN_FROM_ARGUMENT8U: ("<Q", 8)}
_KEPT_STRING = 256  # longer strings are skipped, not read: they are no global's name


class PickleScan(NamedTuple):
    """What :func:`scan_data_pickle` tells without loading: the top-level type and one string value."""

    top: str | None  # "dict", "list", "tuple", "str", "object" (a call) or None when not plain to see
    value: str | None  # the string stored right after the ``key`` string, or None


def scan_data_pickle(path: str | os.PathLike, what: str = "data pickle", key: str | None = None,
                     max_bytes: int = MAX_DATA_PICKLE_BYTES) -> PickleScan:
    """Check every global a pickle names against the rules of :func:`load_data_pickle`, building nothing.

    Walks the opcodes and seeks over long payloads (array data), so the cost is the number of
    opcodes, not the file's size. A ``STACK_GLOBAL`` whose names are not the two strings pushed just
    before it is refused (pickle itself always writes them so).

    Returns:
        :class:`PickleScan`: the type of the first object the pickle builds (the loaded object's type
        for pickles that ``pickle`` wrote; a hand-made one may differ), and with ``key`` the string
        stored right after the first string ``key`` (a dict value such as ``image_path``), or None.

    Raises:
        DataPickleError: as :func:`load_data_pickle` (a refused global, a damaged file, too large).
    """
    name = os.fspath(path)
    try:
        with open(path, "rb") as handle:
            size = os.fstat(handle.fileno()).st_size
            _size_check(size, name, what, max_bytes)
            return _scan(handle, size, key)
    except _Refused as exc:
        raise DataPickleError(name, what, str(exc), refused=True) from None
    except OSError as exc:
        raise DataPickleError(name, what, f"{type(exc).__name__}: {exc}", refused=False) from None
    except (ValueError, EOFError, struct.error) as exc:
        raise DataPickleError(name, what, f"{type(exc).__name__}: {exc}", refused=False) from None


_IN_PLACE = {"SETITEM", "SETITEMS", "APPEND", "APPENDS", "ADDITEMS", "BUILD"}  # the object under stays


def _scan(handle: BinaryIO, size: int, key: str | None) -> PickleScan:
    memo: dict[int, str | None] = {}
    pushed: list[str | None] = []  # the last values pushed (None: not a string we know)
    key_seen, found = False, None
    kinds: list[str] = []  # the stack by kind ("dict", "list", "mark", "any", ...), as pickletools names them
    while True:
        code = handle.read(1)
        if not code:
            raise EOFError("the file ends before the pickle's STOP")
        opcode = pickletools.code2op.get(code.decode("latin1"))
        if opcode is None:
            raise ValueError(f"unknown opcode {code!r} at byte {handle.tell() - 1}")
        arg = _read_arg(handle, opcode, size)
        op = opcode.name
        if op == "STOP":
            if len(kinds) != 1:
                raise ValueError(f"the pickle stops with {len(kinds)} objects on its stack")
            return PickleScan(None if kinds[0] == "any" else kinds[0], found)
        _track_kinds(kinds, opcode)
        if op in ("FRAME", "PROTO") or op in _MEMO_PUT_OPS or op == "MEMOIZE":
            if op == "MEMOIZE":
                memo[len(memo)] = pushed[-1] if pushed else None
            elif op in _MEMO_PUT_OPS:
                memo[int(arg)] = pushed[-1] if pushed else None
            continue
        if op in _STRING_OPS or op in _MEMO_GET_OPS:
            value = memo.get(int(arg)) if op in _MEMO_GET_OPS else arg
            if isinstance(value, bytes):
                value = value.decode("latin1")
            if key_seen and found is None:
                found, key_seen = value, False
            elif key is not None and value == key and found is None:
                key_seen = True
            pushed = (pushed + [value])[-2:]
            continue
        key_seen = False
        if op == "GLOBAL":
            module, _, global_name = str(arg).partition(" ")
            _admitted(module, global_name)
        elif op == "STACK_GLOBAL":
            if len(pushed) < 2 or not all(isinstance(v, str) for v in pushed):
                raise _Refused("pickle names a global it builds at load time, " + _NEVER_NEEDED)
            _admitted(pushed[0], pushed[1])
        elif op in ("EXT1", "EXT2", "EXT4"):
            raise _Refused("pickle names a global through the extension registry, " + _NEVER_NEEDED)
        pushed = [None]


def _track_kinds(kinds: list[str], opcode: pickletools.OpcodeInfo) -> None:
    """Apply one opcode to the stack of kinds (the bookkeeping of ``pickletools.dis``)."""
    name = opcode.name
    if name in _MEMO_PUT_OPS or name in ("MEMOIZE", "PROTO", "FRAME"):
        return
    before = [item.name for item in opcode.stack_before]
    if "mark" in before:
        if "mark" not in kinds:
            raise ValueError(f"{name} without a MARK")
        mark = len(kinds) - 1 - kinds[::-1].index("mark")
        start = mark - before.index("mark")  # SETITEMS / APPENDS also take the container under the mark
        if start < 0:
            raise ValueError(f"{name} on an empty stack")
        taken = kinds[start:]
    else:
        start = len(kinds) - len(before)
        if start < 0:
            raise ValueError(f"{name} on a stack of {len(kinds)} objects")
        taken = kinds[start:]
    del kinds[start:]
    if name in _IN_PLACE:
        kinds.append(taken[0])
    elif name == "DUP":
        kinds.extend(taken * 2)
    else:
        kinds.extend(item.name for item in opcode.stack_after)


def _read_arg(handle: BinaryIO, opcode: pickletools.OpcodeInfo, size: int) -> Any:
    """The opcode's argument; a long string or bytes payload is skipped (None), never read."""
    descriptor = opcode.arg
    if descriptor is None:
        return None
    if descriptor.n in _LENGTH_PREFIX:
        fmt, width = _LENGTH_PREFIX[descriptor.n]
        raw = handle.read(width)
        if len(raw) != width:
            raise EOFError(f"{opcode.name}: truncated length")
        length = struct.unpack(fmt, raw)[0]
        if length < 0 or handle.tell() + length > size:
            raise EOFError(f"{opcode.name}: {length} bytes of payload run past the end of the file")
        if length > _KEPT_STRING or opcode.name == "BYTEARRAY8":
            handle.seek(length, io.SEEK_CUR)
            return None
        payload = handle.read(length)
        if opcode.name.endswith("UNICODE") or opcode.name.endswith("UNICODE8"):
            return payload.decode("utf-8", "surrogatepass")
        return payload
    if opcode.name == "STRING":  # a Python 2 str in protocol 0: any bytes (pickletools wants ASCII)
        line = handle.readline()
        if len(line) < 3 or line[-1:] != b"\n" or line[:1] not in (b"'", b'"') or line[-2:-1] != line[:1]:
            raise ValueError("STRING without quotes and newline")
        return codecs.escape_decode(line[1:-2])[0]
    return descriptor.reader(handle)
