"""Pipelined inference over a sequence of frames: ``Model.stream`` and the batch runner's engine.

Three threads overlap: one pulls items from the source (decoding, when the source decodes
lazily), one runs the network (the C call releases the GIL), and the caller's thread takes the
results (and encodes, displays or writes them). With ``latest_only`` the reader keeps only the
newest item while the network is busy, so a live source's latency stays one inference instead of
a queue that grows; otherwise every item is processed once, in order, and the source is slowed
to the network's pace by a short queue.
"""

from __future__ import annotations

import numbers
import threading
from collections import deque
from collections.abc import Iterable, Iterator
from typing import Any, Callable, Generic, TypeVar

from .errors import InvalidInputError

T = TypeVar("T")
R = TypeVar("R")


class _Finished(Exception):
    """Raised by _Channel.get once the producer has finished and every item is taken."""


class _Channel:
    """A bounded hand-over between two threads. ``put`` blocks while full, except with
    ``latest_only``, where a new item replaces the oldest one waiting (counted in ``dropped``).
    ``finish`` marks the end of the items (with the error that ended them, if any), behind the
    items still waiting; ``cancel`` wakes and stops both sides at once."""

    def __init__(self, capacity: int, latest_only: bool) -> None:
        self._items: deque[Any] = deque()
        self._capacity = capacity
        self._latest_only = latest_only
        self._cond = threading.Condition()
        self._finished = False
        self._error: BaseException | None = None
        self.cancelled = False
        self.dropped = 0

    def put(self, item: Any) -> bool:
        """False once cancelled (the item is not taken)."""
        with self._cond:
            while len(self._items) >= self._capacity and not self.cancelled:
                if self._latest_only:
                    self._items.popleft()
                    self.dropped += 1
                    break
                self._cond.wait()
            if self.cancelled:
                return False
            self._items.append(item)
            self._cond.notify_all()
            return True

    def finish(self, error: BaseException | None = None) -> None:
        with self._cond:
            self._finished, self._error = True, error
            self._cond.notify_all()

    def get(self) -> Any:
        """The next item; raises the producer's error, or _Finished, after the last one."""
        with self._cond:
            while not self._items and not self._finished and not self.cancelled:
                self._cond.wait()
            if self.cancelled:
                raise _Finished
            if self._items:
                item = self._items.popleft()
                self._cond.notify_all()
                return item
            if self._error is not None:
                raise self._error
            raise _Finished

    def cancel(self) -> None:
        with self._cond:
            self.cancelled = True
            self._items.clear()
            self._cond.notify_all()


def _read(source: Iterator[Any], inbox: _Channel) -> None:
    try:
        for item in source:
            if not inbox.put(item):
                break
    except BaseException as e:  # the consumer re-raises it, in order
        inbox.finish(e)
    else:
        inbox.finish()
    finally:
        close = getattr(source, "close", None)
        if close is not None:
            close()


def _work(fn: Callable[[Any], Any], inbox: _Channel, outbox: _Channel) -> None:
    while True:
        try:
            item = inbox.get()
        except _Finished:
            outbox.finish()
            return
        except BaseException as e:
            outbox.finish(e)
            return
        try:
            result = fn(item)
        except BaseException as e:
            inbox.cancel()
            outbox.finish(e)
            return
        if not outbox.put((item, result)):
            return


class Pipeline(Generic[T, R]):
    """An iterator of ``(item, fn(item))`` over ``items``, computed ahead in two threads.

    An exception raised by the source or by ``fn`` is raised here, after the results before
    it. ``dropped`` counts the items skipped with ``latest_only``. ``close()`` (or leaving a
    ``with`` block, or dropping the iterator) stops both threads: the network thread after its
    current item; the reader after the source's current item, when it closes the source (if the
    source has a ``close``, as generators do).
    """

    def __init__(
        self,
        items: Iterable[T],
        fn: Callable[[T], R],
        *,
        latest_only: bool = False,
        depth: int = 2,
    ) -> None:
        # Checked before any thread starts, so that a bad argument leaves nothing running.
        try:
            source = iter(items)
        except TypeError:
            raise InvalidInputError(
                f"the source must be an iterable of frames (a list, a generator, a media.Video "
                f"or a media.Camera), got {type(items).__name__}"
            ) from None
        if not callable(fn):
            raise InvalidInputError(f"fn must be callable, got {type(fn).__name__}")
        if isinstance(depth, bool) or not isinstance(depth, numbers.Integral) or depth < 1:
            # a queue of 0 would never take an item: the reader would wait for ever
            raise InvalidInputError(f"depth must be a positive integer, got {depth!r}")
        self._inbox = _Channel(1 if latest_only else int(depth), latest_only)
        # Results are never dropped: with latest_only a slow consumer makes the network wait,
        # and the reader meanwhile keeps replacing the frame it will take next.
        self._outbox = _Channel(1 if latest_only else int(depth), False)
        # The threads hold the channels, not this object, so that dropping the iterator (a
        # `break` out of a for loop) collects it and __del__ stops them.
        self._reader = threading.Thread(
            target=_read, args=(source, self._inbox), name="pydnet-read", daemon=True
        )
        self._worker = threading.Thread(
            target=_work, args=(fn, self._inbox, self._outbox), name="pydnet-infer", daemon=True
        )
        self._reader.start()
        self._worker.start()

    @property
    def dropped(self) -> int:
        return self._inbox.dropped

    def __iter__(self) -> Pipeline[T, R]:
        return self

    def __next__(self) -> tuple[T, R]:
        try:
            return self._outbox.get()
        except _Finished:
            self.close()
            raise StopIteration from None
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        self._inbox.cancel()
        self._outbox.cancel()
        if threading.current_thread() is not self._worker:
            self._worker.join()
        # The reader is not joined: it may be inside a source that blocks (a camera waiting for
        # its next frame); it stops, and closes the source, as soon as that item comes.

    def __enter__(self) -> Pipeline[T, R]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        inbox = getattr(self, "_inbox", None)
        if inbox is not None:
            inbox.cancel()
            self._outbox.cancel()
