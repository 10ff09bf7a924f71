"""The only place mempose opens onnxruntime sessions: library-safe by default, one shared pool on request.

Two ways to run the three MemPose graphs on a small CPU without them fighting over cores:

* **Library default (per-session pools, no spinning).** Every session owns an intra-op pool, as any
  other onnxruntime user's does, but its threads do not spin after a run
  (``session.intra_op.allow_spinning = 0``). Spinning pools were what made the three graphs, run one
  after another, steal cores from each other (``cpu_baseline.md`` measured 1.8x per frame). This never
  touches onnxruntime's process-wide state, so a robot process can open its own
  ``ort.InferenceSession`` (a detector, say) before and after a mempose ``Predictor``.
* **One global pool (opt-in).** :func:`configure_global_pool` creates onnxruntime's process-wide pool
  and every later mempose session attaches to it (``use_per_session_threads = False``). onnxruntime
  makes this one-way: afterwards any session that asks for its own pool is refused, in the whole
  process. Only programs that own the process call it: ``mempose-run`` and ``benchmarks/fps.py``.

If something else in the process created a global pool itself, a per-session open is refused by
onnxruntime; :func:`open_session` then attaches to that pool instead.
"""
from __future__ import annotations

import os
import threading
import warnings

import onnxruntime as ort

__all__ = ["configure_global_pool", "global_pool_threads", "open_session", "session_options"]

_lock = threading.Lock()
_pool_threads: int | None = None  # None: mempose created no global pool
_foreign_pool = False  # a global pool made by someone else was detected
_warned_sizes: set[int] = set()
_GLOBAL_POOL_REFUSAL = "use_per_session_threads must be false"  # onnxruntime's words


def configure_global_pool(threads: int | None) -> int:
    """Create onnxruntime's process-wide pool (``threads``; None or 0: one per physical core).

    Call it once, before any session is opened, only in a program that owns the process; every mempose
    session opened afterwards attaches to it. A later call with another size keeps the pool and warns.
    """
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
                          f"the request for {wanted} is ignored (the pool is process-wide)", stacklevel=2)
        return _pool_threads


def global_pool_threads() -> int | None:
    """Size of the pool :func:`configure_global_pool` made (0: onnxruntime's default), or None."""
    return _pool_threads


def _uses_global_pool() -> bool:
    return _pool_threads is not None or _foreign_pool


def session_options(threads: int | None = None, optimization: str = "all") -> ort.SessionOptions:
    """Options for a mempose session; ``optimization`` is ``all`` or ``none``.

    With a global pool the session attaches to it (``threads`` is then the pool's business); otherwise it
    gets its own non-spinning pool of ``threads`` threads (None: one per physical core).
    """
    if threads is not None and int(threads) < 1:
        raise ValueError(f"threads must be at least 1 (or None for one per core), got {threads}")
    options = ort.SessionOptions()
    options.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimization == "all"
                                        else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    options.log_severity_level = 3
    _set_threading(options, threads)
    return options


def _set_threading(options: ort.SessionOptions, threads: int | None) -> None:
    if _uses_global_pool():
        if threads and _pool_threads and int(threads) != _pool_threads and int(threads) not in _warned_sizes:
            _warned_sizes.add(int(threads))
            warnings.warn(f"onnxruntime's global thread pool has {_pool_threads} threads; the request for "
                          f"{threads} is ignored (the pool is process-wide)", stacklevel=4)
        options.use_per_session_threads = False
        return
    options.use_per_session_threads = True
    options.intra_op_num_threads = int(threads or 0)
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.add_session_config_entry("session.inter_op.allow_spinning", "0")


def open_session(model: str | os.PathLike | bytes, threads: int | None = None,
                 options: ort.SessionOptions | None = None) -> ort.InferenceSession:
    """A CPU ``InferenceSession`` for a file path or serialized model (see the module docstring)."""
    global _foreign_pool
    if options is None:
        options = session_options(threads)
    else:
        _set_threading(options, threads)
    source = model if isinstance(model, bytes) else str(model)
    try:
        return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])
    except Exception as exc:
        if _uses_global_pool() or _GLOBAL_POOL_REFUSAL not in str(exc):
            raise
    # Another part of the process made onnxruntime's global pool: per-session pools are now refused.
    with _lock:
        _foreign_pool = True
    options.use_per_session_threads = False
    return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])
