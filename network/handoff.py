"""The hand-off from Zenoh's callback threads to a role's loop: a queue whose timed get returns.

CPython's queue.SimpleQueue (3.11 and 3.12; 3.13.0 does not) can wait forever in
get(timeout=t): when the thread is held up inside get for longer than t (preempted on a
loaded machine, or the process stopped), the wait it computes for what is left is negative,
and to the lock underneath a negative wait is an endless one. Measured here: get(timeout=1e-6)
between put/get pairs, the process stopped for 0.5 ms every 1.2 ms, hung within seconds on
3.11.7 and 3.12.1; in CI a clock waiting a few microseconds for its next tick hung so, and the
whole run with it. The wait below is a lock's acquire(timeout=...), which bounds it correctly.
"""

from __future__ import annotations

import collections
import queue
import threading
from time import monotonic
from typing import Generic, TypeVar

T = TypeVar("T")


class Handoff(Generic[T]):
    """Many producers (callbacks), one consumer (the role's loop); put never blocks."""

    def __init__(self) -> None:
        self._items: collections.deque[T] = collections.deque()
        self._ready = threading.Lock()  # held by the consumer while it found nothing
        self._ready.acquire()

    def put(self, item: T) -> None:
        """Hand `item` over to the consumer (from any thread; never blocks).

        Args:
            item: the item.
        """
        self._items.append(item)  # before the release: a woken consumer finds it
        if self._ready.locked():
            try:  # noqa: SIM105 (suppress() would cost more than the rest of put)
                self._ready.release()
            except RuntimeError:  # another producer released it first
                pass

    def get(self, timeout: float) -> T:
        """The oldest item; queue.Empty once `timeout` seconds passed without one."""
        items = self._items
        try:
            return items.popleft()
        except IndexError:
            pass
        deadline = monotonic() + timeout
        while True:
            left = deadline - monotonic()
            # never a wait <= 0: to a lock, -1 is "forever" (the bug above)
            waited = left > 0 and self._ready.acquire(timeout=left)
            try:
                return items.popleft()
            except IndexError:
                if not waited:
                    raise queue.Empty from None
            # woken by a put whose item an earlier get took: wait for the next

    def get_nowait(self) -> T:
        """The oldest item; raises queue.Empty when there is none."""
        try:
            return self._items.popleft()
        except IndexError:
            raise queue.Empty from None

    def empty(self) -> bool:
        """Whether no item waits."""
        return not self._items
