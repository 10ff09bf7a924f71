"""mempose.safe_pickle: data pickles of every protocol (Python 2 style too) load as pickle.load does;
hostile ones are refused, provably without running anything (each payload would create a file)."""
from __future__ import annotations

import codecs
import io
import os
import pickle
import struct
import subprocess
import warnings

import numpy as np
import pytest

from mempose.safe_pickle import DataPickleError, load_data_pickle, scan_data_pickle

try:
    from numpy._core import multiarray as numpy_multiarray
except ImportError:  # NumPy 1.x
    from numpy.core import multiarray as numpy_multiarray


def same(a, b) -> bool:
    """Deep equality that also compares array dtypes, shapes, memory order and writeability."""
    if isinstance(a, np.ndarray):
        if not (isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
                and a.flags.f_contiguous == b.flags.f_contiguous and a.flags.writeable == b.flags.writeable):
            return False
        if a.dtype.hasobject:
            return all(same(x, y) for x, y in zip(a.ravel(), b.ravel()))
        return bool(np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"))
    if isinstance(a, dict):
        return type(a) is type(b) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.generic):
        return type(a) is type(b) and a.tobytes() == b.tobytes()
    return type(a) is type(b) and a == b


def nocs_label(n: int = 3) -> dict:
    """A ``_label.pkl`` as the NOCS / DPDN tools write it."""
    rng = np.random.default_rng(0)
    return {
        "instance_ids": list(range(1, n + 1)),
        "class_ids": np.arange(1, n + 1, dtype=np.int64),
        "bboxes": rng.integers(0, 480, (n, 4)).astype(np.int32),
        "model_list": [f"mug_{k}" for k in range(n)],
        "translations": rng.standard_normal((n, 3)).astype(np.float32),
        "rotations": rng.standard_normal((n, 3, 3)),  # float64
        "scales": rng.random(n).astype(np.float32),
        "sizes": rng.random((n, 3)).astype(np.float32),
        "handle_visibility": [1] * n,
    }


def results_pickle() -> dict:
    """A Mask R-CNN ``results_*.pkl`` as distributed for REAL275."""
    rng = np.random.default_rng(1)
    return {
        "image_path": "data/real/test/scene_1/0000",
        "pred_masks": rng.random((48, 64, 2)) > 0.5,
        "pred_class_ids": np.array([1, 6], dtype=np.int32),
        "pred_scores": np.array([0.9, 0.5], dtype=np.float32),
        "pred_bboxes": np.array([[1, 2, 3, 4], [5, 6, 7, 8]], dtype=np.int32),
        "gt_RTs": np.tile(np.eye(4), (2, 1, 1)),
        "gt_handle_visibility": np.ones(2, dtype=np.int64),
    }


def every_kind() -> dict:
    return {
        "label": nocs_label(),
        "results": results_pickle(),
        "dtypes": [np.arange(6, dtype=d).reshape(2, 3) for d in ("u1", "u2", "i4", "i8", "f2", "f4", "f8", "c16")],
        "big_endian": np.arange(3, dtype=">i4"),
        "fortran": np.asfortranarray(np.ones((2, 3))),
        "strided": np.arange(12.0).reshape(3, 4)[:, ::2],
        "zero_d": np.array(2.5),
        "empty": np.zeros((0, 3), np.float32),
        "strings": np.array(["ab", "c"]),
        "bytes_array": np.array([b"x", b"yz"]),
        "objects": np.array([1, "x", None, [2.0]], dtype=object),
        "scalars": (np.float64(1.5), np.int32(-3), np.bool_(True), np.float32(np.nan)),
        "dtype": np.dtype("f8"),
        "plain": [1, 2.0, 3 + 4j, "s", b"b", b"", None, True, {1, 2}, frozenset({3}), (1,), 10**30],
    }


def py2_style_pickle(obj, protocol: int) -> bytes:
    """``obj`` pickled as Python 2's cPickle wrote it: every str and bytes as a Python 2 ``str``
    (STRING / BINSTRING), NumPy under its 1.x module names (what the NOCS tools produced)."""
    class Py2Pickler(pickle._Pickler):
        dispatch = pickle._Pickler.dispatch.copy()

        def save_py2_str(self, value):
            data = value.encode("latin1") if isinstance(value, str) else value
            if self.proto >= 1 and len(data) < 256:
                self.write(pickle.SHORT_BINSTRING + bytes([len(data)]) + data)
            elif self.proto >= 1:
                self.write(pickle.BINSTRING + struct.pack("<i", len(data)) + data)
            else:
                self.write(pickle.STRING + b"'" + codecs.escape_encode(data)[0] + b"'\n")
            self.memoize(value)

        dispatch[str] = save_py2_str
        dispatch[bytes] = save_py2_str

    handle = io.BytesIO()
    Py2Pickler(handle, protocol=protocol).dump(obj)
    return handle.getvalue().replace(b"numpy._core.", b"numpy.core.")


def load_both(raw: bytes):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # numpy.core names of old pickles
        reference = pickle.loads(raw, encoding="latin1")
    return reference, load_data_pickle(io.BytesIO(raw))


@pytest.mark.parametrize("protocol", [0, 1, 2, 3, 4, 5])
def test_data_pickles_load_as_pickle_load_does(protocol, tmp_path):
    raw = pickle.dumps(every_kind(), protocol=protocol)
    reference, loaded = load_both(raw)
    assert same(reference, loaded)
    path = tmp_path / "data.pkl"
    path.write_bytes(raw)
    assert same(reference, load_data_pickle(path, "data"))
    assert scan_data_pickle(path).top == "dict"


@pytest.mark.parametrize("protocol", [0, 2])
def test_python2_style_pickles(protocol, tmp_path):
    path = tmp_path / "results_0.pkl"
    path.write_bytes(py2_style_pickle(results_pickle(), protocol))
    assert scan_data_pickle(path, key="image_path") == ("dict", "data/real/test/scene_1/0000")
    for obj in (nocs_label(), results_pickle()):
        raw = py2_style_pickle(obj, protocol)
        # every string is a Python 2 str (bytes when not decoded), NumPy under its 1.x names
        assert isinstance(next(iter(pickle.loads(raw, encoding="bytes"))), bytes)
        assert b"numpy.core.multiarray" in raw and b"numpy._core" not in raw
        reference, loaded = load_both(raw)
        assert same(reference, loaded)
        # Python 2 strs come back as str (latin1), their arrays with the right dtypes.
        assert isinstance(next(iter(loaded)), str)
    label = load_data_pickle(io.BytesIO(py2_style_pickle(nocs_label(), protocol)))
    assert label["model_list"] == ["mug_0", "mug_1", "mug_2"] and label["rotations"].dtype == np.float64
    assert label["bboxes"].dtype == np.int32 and label["translations"].flags.writeable


# ------------------------------------------------------------------------------------ hostile files
class Payload:
    """Pickles as ``call(*args)``: what a hostile file makes pickle.load run."""

    def __init__(self, call, *args):
        self.call, self.args = call, args

    def __reduce__(self):
        return self.call, self.args


def hostile_objects(sentinel: str) -> dict:
    touch = f"open({sentinel!r}, 'w').close()"
    return {
        "os.system": Payload(os.system, f"touch {sentinel}"),
        "subprocess.Popen": Payload(subprocess.Popen, ["touch", sentinel]),
        "builtins.eval": Payload(eval, touch),
        "builtins.exec": Payload(exec, touch),
        "object array": np.array([1, Payload(os.system, f"touch {sentinel}")], dtype=object),
        "nested in a dict": {"rotations": np.eye(3), "extra": {"deeper": [Payload(os.system, f"touch {sentinel}")]}},
    }


def getattr_pickle(sentinel: str) -> bytes:
    """``getattr(__import__('os'), 'system')('touch SENTINEL')`` in protocol 0 opcodes."""
    return (b"cbuiltins\ngetattr\n(cbuiltins\n__import__\n(Vos\ntRVsystem\ntR(V" + f"touch {sentinel}".encode()
            + b"\ntR.")


NAMED = {"os.system": "posix.system", "subprocess.Popen": "subprocess.Popen", "builtins.eval": "builtins.eval",
         "builtins.exec": "builtins.exec", "object array": "posix.system", "nested in a dict": "posix.system"}


@pytest.mark.parametrize("protocol", [2, 4, 5])
@pytest.mark.parametrize("case", list(NAMED))
def test_hostile_pickle_refused_and_nothing_ran(case, protocol, tmp_path):
    sentinel = tmp_path / "ran"
    path = tmp_path / "x.pkl"
    path.write_bytes(pickle.dumps(hostile_objects(str(sentinel))[case], protocol=protocol))
    for load in (lambda: load_data_pickle(path, "label"), lambda: scan_data_pickle(path, "label")):
        with pytest.raises(DataPickleError) as info:
            load()
        message = str(info.value)
        assert message.startswith(f"{path}: refused to load the label: pickle wants to call {NAMED[case]}, "
                                  f"which a data file never needs"), message
        assert info.value.refused and "\n" not in message
    assert not sentinel.exists()
    # The payload is live: the plain pickle.load that this module replaces runs it.
    result = pickle.loads(path.read_bytes())
    if isinstance(result, subprocess.Popen):
        result.wait()
    assert sentinel.exists()


def test_getattr_chain_refused_at_its_first_global(tmp_path):
    sentinel = tmp_path / "ran"
    path = tmp_path / "x.pkl"
    path.write_bytes(getattr_pickle(str(sentinel)))
    with pytest.raises(DataPickleError, match="pickle wants to call builtins.getattr"):
        load_data_pickle(path)
    with pytest.raises(DataPickleError, match="pickle wants to call builtins.getattr"):
        scan_data_pickle(path)
    assert not sentinel.exists()
    pickle.loads(path.read_bytes())
    assert sentinel.exists()


class StatefulPayload(Payload):
    """Pickles as ``call(*args)`` followed by BUILD with ``state`` (how NumPy pickles arrays and dtypes)."""

    def __init__(self, call, args, state):
        super().__init__(call, *args)
        self.state = state

    def __reduce__(self):
        return self.call, self.args, self.state


@pytest.mark.parametrize("obj, reason", [
    # NumPy's own __setstate__ would read past this list (an interpreter crash): refused, not handed on.
    (StatefulPayload(numpy_multiarray._reconstruct, (np.ndarray, (0,), b"b"), (1, (10**6,), np.dtype("O"), False, [1])),
     "an object array of shape (1000000,) with a list of 1 items"),
    (StatefulPayload(numpy_multiarray._reconstruct, (np.ndarray, (0,), b"b"), (1, (10**4,), np.dtype("f8"), False, b"x")),
     "shape (10000,) and dtype float64 with 1 bytes of data (it needs 80000)"),
    (Payload(numpy_multiarray._reconstruct, np.ndarray, (10**6, 10**6), b"b"), "non-empty shape (1000000, 1000000)"),
    (Payload(np.ndarray, (10**8,)), "pickle calls numpy.ndarray itself"),
    (Payload(bytes, 10**12), "bytes() with arguments"),
    (Payload(codecs.encode, "text", "rot13"), "codec 'rot13'"),
    (np.zeros(2, dtype=[("a", "f4"), ("b", "i4")]), "dtype 'V8'"),
    (np.array(["2020-01-01"], dtype="datetime64[D]"), "dtype 'M8'"),
    # A dtype's state carries NumPy's flags verbatim: "holds objects" on raw bytes would make NumPy
    # read file bytes as pointers. The loader builds dtypes itself, of plain kinds only.
    (StatefulPayload(np.dtype, ("V8", False, True), (3, "|", None, None, None, 8, 1, 0x01 | 0x10)), "dtype 'V8'"),
    (StatefulPayload(np.dtype, ("f8", False, True), (3, "<", None, None, None, 4, 1, 0)),
     "its state says 4 bytes per item, not 8"),
    (StatefulPayload(np.dtype, ("f8", False, True), (3, "<", None, ("a",), {"a": (np.dtype("f8"), 0)}, 8, 1, 0)),
     "with fields or sub-arrays"),
])
def test_numpy_calls_outside_what_numpy_writes_are_refused(obj, reason):
    for protocol in (2, 4):
        with pytest.raises(DataPickleError, match="refused to load") as info:
            load_data_pickle(io.BytesIO(pickle.dumps(obj, protocol=protocol)))
        assert reason in str(info.value)


def test_build_on_an_admitted_global_is_refused():
    # numpy.dtype (the loader's stand-in for it) followed by BUILD with an attribute dict
    raw = b"\x80\x02cnumpy\ndtype\n}U\x04spamU\x03eggsb."
    with pytest.raises(DataPickleError, match="tries to change Dtype"):
        load_data_pickle(io.BytesIO(raw))


def test_scan_follows_memo_and_refuses_names_it_cannot_see(tmp_path):
    path = tmp_path / "x.pkl"
    # STACK_GLOBAL whose module name comes back from the memo (BINGET), as pickle writes a repeated name
    path.write_bytes(b"\x80\x04\x8c\x05posix\x940h\x00\x8c\x06system\x94\x93\x94.")
    with pytest.raises(DataPickleError, match="pickle wants to call posix.system"):
        scan_data_pickle(path)
    # names that are not the two strings pushed right before STACK_GLOBAL
    path.write_bytes(b"\x80\x04\x8c\x05posix\x94\x8c\x06system\x94(\x93.")
    with pytest.raises(DataPickleError, match="builds at load time"):
        scan_data_pickle(path)


def test_scan_reads_image_path_and_the_top_level_type(tmp_path):
    path = tmp_path / "results_0.pkl"
    for protocol in range(6):
        path.write_bytes(pickle.dumps(results_pickle(), protocol=protocol))
        assert scan_data_pickle(path, key="image_path") == ("dict", "data/real/test/scene_1/0000")
        path.write_bytes(pickle.dumps([results_pickle()], protocol=protocol))
        assert scan_data_pickle(path, key="image_path").top == "list"
    path.write_bytes(pickle.dumps(results_pickle(), protocol=4)[:-40])
    with pytest.raises(DataPickleError, match="cannot unpickle") as info:
        scan_data_pickle(path)
    assert not info.value.refused


def test_size_cap_and_damaged_files(tmp_path):
    path = tmp_path / "big.pkl"
    path.write_bytes(pickle.dumps(np.zeros(1000), protocol=4))
    with pytest.raises(DataPickleError, match=r"big.pkl: refused to load the label: the file has \d+ bytes, "
                                              r"above the 1000-byte cap"):
        load_data_pickle(path, "label", max_bytes=1000)
    with pytest.raises(DataPickleError, match="above the 1000-byte cap"):
        scan_data_pickle(path, "label", max_bytes=1000)
    assert load_data_pickle(path, "label").shape == (1000,)
    path.write_bytes(b"not a pickle")
    with pytest.raises(DataPickleError, match=r"big.pkl: cannot unpickle the label \(UnpicklingError"):
        load_data_pickle(path, "label")
    deep = b"\x80\x02" + b"]" * 200_000 + b"a" * 199_999 + b"."  # lists nested 200000 deep
    with pytest.raises(DataPickleError, match="nested too deeply"):
        load_data_pickle(io.BytesIO(deep))
