"""Reading one item ahead in a background thread: :class:`ReadAhead` (mempose-run's frames).

While the consumer works on item ``i`` (a frame posed by the graphs), one daemon thread reads item
``i + 1`` (the frame's files read and their PNGs decoded). onnxruntime and ``cv2.imdecode`` release the
GIL, so the two overlap. At most one item is read ahead: the thread starts ``i + 1`` only once the
consumer has taken ``i``, so at most two items live at once (the one in use and the next).
It helps when a core has idle moments and costs when none has (docs/performance.md, "Reading the
next frame ahead"), hence ``mempose-run --no-prefetch``.
"""
from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Generic, TypeVar

T = TypeVar("T")

#: How long :meth:`ReadAhead.close` waits for a read in flight; a read that takes longer (a hung file
#: system) is left to its daemon thread, which never keeps the process alive.
CLOSE_WAIT_S = 1.0
# SIGINT and SIGTERM are the main thread's to handle (mempose-run's StopSignals): blocked in the reader,
# so the kernel never hands one to a thread that cannot raise it.
_MAIN_THREAD_SIGNALS = frozenset({signal.SIGINT, signal.SIGTERM})
_EMPTY = object()  # nothing read yet (a read may return None)


class ReadAhead(Generic[T]):
    """``read(name)`` for each of ``names`` in order, one name ahead of the consumer, in a daemon thread.

    Iterating yields ``(name, value)``: ``value`` is what ``read(name)`` returned or the exception it
    raised (delivered at its own name, for the consumer to raise as a read in its own thread would).
    :meth:`close` (or leaving the ``with`` block) stops reading; a read in flight is discarded.
    """

    def __init__(self, read: Callable[[str], T], names: Sequence[str], *, close_wait_s: float = CLOSE_WAIT_S) -> None:
        self._read = read
        self._names = list(names)
        self._close_wait_s = close_wait_s
        self._cond = threading.Condition()
        self._taken = 0  # items the consumer has taken: the thread may read item number _taken
        self._ready: object = _EMPTY  # the next item's value, once read
        self._closed = False
        self._finished = False  # the thread has returned (after the last read, or closed)
        self._thread = threading.Thread(target=self._work, name="mempose-read-ahead", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        if hasattr(signal, "pthread_sigmask"):
            signal.pthread_sigmask(signal.SIG_BLOCK, _MAIN_THREAD_SIGNALS)
        try:
            self._read_all()
        finally:
            with self._cond:
                self._finished = True
                self._cond.notify_all()

    def _read_all(self) -> None:
        for number, name in enumerate(self._names):
            with self._cond:
                while not self._closed and self._taken < number:  # one ahead: wait until the previous is taken
                    self._cond.wait()
                if self._closed:
                    return
            try:
                value: object = self._read(name)
            except BaseException as exc:  # any: the consumer raises it at this item, as its own read would
                value = exc
            with self._cond:
                if self._closed:
                    return
                self._ready = value
                self._cond.notify_all()
            del value  # the thread keeps no item (nor an exception's traceback) once it is handed over

    def __iter__(self) -> Iterator[tuple[str, T | BaseException]]:
        return self

    def __next__(self) -> tuple[str, T | BaseException]:
        """The next name and its value, waiting for its read to end (StopIteration after the last or
        once closed)."""
        with self._cond:
            if self._closed or self._taken >= len(self._names):
                raise StopIteration
            while self._ready is _EMPTY and not self._closed:
                if self._finished:  # a bug, not a hang: the thread returned before this item
                    raise RuntimeError(f"the read-ahead thread ended without item {self._taken}")
                self._cond.wait()
            if self._closed:  # closed from another thread while waiting
                raise StopIteration
            value, self._ready = self._ready, _EMPTY
            name = self._names[self._taken]
            self._taken += 1  # lets the thread start the next read
            self._cond.notify_all()
        return name, value  # type: ignore[return-value]

    def close(self) -> None:
        """Stop reading: no read starts after this, an item read ahead is dropped, and a read in flight is
        waited for at most ``close_wait_s`` (then left to end in its daemon thread, its result unused)."""
        with self._cond:
            self._closed = True
            self._ready = _EMPTY
            self._cond.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join(self._close_wait_s)

    @property
    def next_name(self) -> str | None:
        """The name of the item :meth:`__next__` yields next (None after the last one or once closed)."""
        with self._cond:
            return None if self._closed or self._taken >= len(self._names) else self._names[self._taken]

    @property
    def reading(self) -> bool:
        """Whether the reader thread is still alive (a read in flight after :meth:`close`)."""
        return self._thread.is_alive()

    def __enter__(self) -> ReadAhead[T]:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
