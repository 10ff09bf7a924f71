"""One onnxruntime thread pool for the whole process, and the only place sessions are opened.

By default every ``InferenceSession`` owns an intra-op pool whose threads spin after each run; the
three MemPose graphs run one after another, so on a small CPU each idle-spinning pool steals cores
from the next graph (cpu_baseline.md measured 1.8x per frame). Here the first session of the process
creates one global pool (``set_global_thread_pool_sizes``) and every session, ours and the tests',
attaches to it (``use_per_session_threads = False``).

onnxruntime makes this process-wide and one-way: once a global pool exists, a session that asks for
its own pool is refused. So nothing in mempose calls ``ort.InferenceSession`` directly; it calls
:func:`open_session`. The pool size is fixed by the first call (``threads``; None or 0 means
onnxruntime's default, one thread per physical core); a later call asking for a different size
keeps the existing pool and says so once.
"""
from __future__ import annotations

import os
import threading
import warnings

import onnxruntime as ort

__all__ = ["configure_global_pool", "global_pool_threads", "open_session", "session_options"]

_lock = threading.Lock()
_pool_threads: int | None = None  # None: no global pool created yet
_warned_sizes: set[int] = set()


def _ensure_global_pool(threads: int | None) -> int:
    global _pool_threads
    wanted = int(threads or 0)
    with _lock:
        if _pool_threads is None:
            # inter-op 1: the graphs run sequentially; parallelism is inside each op.
            ort.set_global_thread_pool_sizes(wanted, 1)
            _pool_threads = wanted
        elif wanted and wanted != _pool_threads and wanted not in _warned_sizes:
            _warned_sizes.add(wanted)
            warnings.warn(f"onnxruntime's global thread pool already has {_pool_threads or 'default'} threads; "
                          f"the request for {wanted} is ignored (the pool is process-wide)", stacklevel=3)
        return _pool_threads


def configure_global_pool(threads: int | None) -> int:
    """Create the process's pool now with ``threads`` (before any library code opens a session)."""
    return _ensure_global_pool(threads)


def global_pool_threads() -> int | None:
    """Size of the process's pool (0: onnxruntime's default), or None before the first session."""
    return _pool_threads


def session_options(threads: int | None = None, optimization: str = "all") -> ort.SessionOptions:
    """Options attached to the global pool; ``optimization`` is ``all`` or ``none``."""
    _ensure_global_pool(threads)
    options = ort.SessionOptions()
    options.use_per_session_threads = False
    options.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimization == "all"
                                        else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    options.log_severity_level = 3
    return options


def open_session(model: str | os.PathLike | bytes, threads: int | None = None,
                 options: ort.SessionOptions | None = None) -> ort.InferenceSession:
    """A CPU ``InferenceSession`` for a file path or serialized model, on the global pool."""
    if options is None:
        options = session_options(threads)
    else:
        _ensure_global_pool(threads)
        options.use_per_session_threads = False
    source = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])
