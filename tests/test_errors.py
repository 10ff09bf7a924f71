"""Every error mempose raises on purpose is a :class:`mempose.errors.MemPoseError` and keeps its old base.

The classes are found by walking the package (a new module's error class is covered without editing
this file); real failing calls (no mocks) show one ``except MemPoseError`` catches them.
"""
from __future__ import annotations

import importlib
import inspect
import json
import pickle
import pkgutil

import numpy as np
import pytest

import mempose
from mempose.errors import MemPoseError


def _error_classes() -> list[type[Exception]]:
    classes = []
    for info in pkgutil.walk_packages(mempose.__path__, "mempose."):
        module = importlib.import_module(info.name)
        for name, value in vars(module).items():
            # Private classes (manifest._Invalid, safe_pickle._Refused) are caught inside their module.
            if (inspect.isclass(value) and issubclass(value, Exception) and value.__module__ == module.__name__
                    and not name.startswith("_") and value is not MemPoseError):
                classes.append(value)
    return classes


ERROR_CLASSES = _error_classes()


def test_the_walk_finds_the_known_error_classes():
    # Guards the walk: a broken walk would make the next test pass vacuously.
    names = {cls.__name__ for cls in ERROR_CLASSES}
    for name in ("FrameError", "ManifestError", "MemoryBankError", "DataPickleError", "DetectionError",
                 "InstanceError", "CheckpointError", "ExportError", "QuantizeError", "UsageError",
                 "ResultFormatError", "DinoV2LoadError", "ResNetLoadError", "TrainUsageError", "SynthUsageError"):
        assert name in names, name


@pytest.mark.parametrize("cls", ERROR_CLASSES, ids=lambda cls: f"{cls.__module__}.{cls.__name__}")
def test_every_error_class_is_a_mempose_error_and_keeps_its_builtin_base(cls):
    assert issubclass(cls, MemPoseError)
    # ``except ValueError`` / ``except RuntimeError`` callers keep working.
    assert issubclass(cls, (ValueError, RuntimeError)), cls.__mro__


def test_known_bases_are_unchanged():
    from mempose.export.exporter import ExportError
    from mempose.runtime.manifest import ManifestError
    assert issubclass(ManifestError, ValueError) and issubclass(ExportError, RuntimeError)


def _caught(call) -> MemPoseError:
    try:
        call()
    except MemPoseError as exc:
        return exc
    raise AssertionError(f"{call} raised nothing")


def test_load_manifest_on_an_empty_directory(tmp_path):
    from mempose.runtime.manifest import ManifestError, load_manifest
    exc = _caught(lambda: load_manifest(tmp_path))
    assert isinstance(exc, ManifestError) and str(tmp_path) in str(exc)


def test_read_detections_on_a_bad_file(tmp_path):
    from mempose.data.detections import DetectionError, read_detections
    path = tmp_path / "frame.json"
    path.write_text(json.dumps({"not": "a list"}))
    exc = _caught(lambda: read_detections(path, (48, 64)))
    assert isinstance(exc, DetectionError) and str(exc).startswith(f"{path}: ")


def test_a_refused_pickle(tmp_path):
    from mempose.safe_pickle import DataPickleError, load_data_pickle
    path = tmp_path / "label.pkl"
    path.write_bytes(pickle.dumps(np.random.default_rng))  # names a callable: refused, never run
    exc = _caught(lambda: load_data_pickle(path, "label"))
    assert isinstance(exc, DataPickleError) and exc.refused and str(exc).startswith(f"{path}: refused")


def test_a_damaged_memory_bank(tmp_path):
    from mempose.memory_bank import MemoryBank
    from mempose.memory_bank.bank import MemoryBankError
    path = tmp_path / "memory_bank.npz"
    path.write_bytes(b"not a zip archive")
    exc = _caught(lambda: MemoryBank.load(path))
    assert isinstance(exc, MemoryBankError) and str(path) in str(exc)


def test_a_usage_error_still_reads_as_a_value_error():
    from mempose.cli_common import OneLineParser
    parser = OneLineParser(prog="mempose-x")
    parser.add_argument("--n", type=int)
    with pytest.raises(ValueError) as info:  # the old base still catches it
        parser.parse_args(["--n", "x"])
    assert isinstance(info.value, MemPoseError)
