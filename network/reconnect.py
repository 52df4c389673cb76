"""What every role does when the run's hub dies and comes back.

When the hub (the router-mode session every process connects to) dies, each client loses its
link: it sees every liveliness token of the run go, the hub's own ("router") included. Zenoh
reconnects it to the restarted hub by itself (network/session.py sets a short retry period)
and declares its subscribers and tokens again, so each role then sees the others' tokens come
back one by one, as they reconnect. A put while a link is down is dropped without an error.

So a role must (1) not take the vanished tokens for deaths while the hub is gone, and (2) put
again what may have been lost: :class:`HubWatch` follows the hub's token and says when to
resend; :class:`Resend` keeps a role's last messages and puts them again, marked with the
attachment :data:`RESEND`. A token that comes back after the hub went means its role has
reconnected (its subscribers are declared before its token, and Zenoh declares them again in
that order), so every role resends at each such return: the last role to reconnect gets it
all. Receivers take a copy as at most what they missed: the proxy ignores a copy of a packet
it has or no longer needs, an agent an inbox of a step done, the clock a step record it has
seen, and the recorder a copy of a message it has written (nothing on the record twice).
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

import zenoh

from testudo.logformat import names

RESEND = b"resend"  # the attachment of a message put again
HUB = "router"  # the hub's liveliness role (testudo router --run-id)
RECOVER_S = 60.0  # after the hub's return, a token coming back still asks for a resend


def is_copy(sample: zenoh.Sample) -> bool:
    """True for a message put again by :meth:`Resend.again`."""
    att = sample.attachment
    return att is not None and att.to_bytes() == RESEND


class Resend:
    """A role's last `keep` messages, put again on request (after the hub's return)."""

    def __init__(self, keep: int) -> None:
        self._ring: collections.deque[tuple[zenoh.Publisher, bytes]] = collections.deque(
            maxlen=keep
        )

    def put(self, pub: zenoh.Publisher, data: bytes) -> None:
        """Put `data` on `pub` and keep it, to be put again after an outage.

        Args:
            pub: the publisher.
            data: the payload.
        """
        pub.put(data)
        self._ring.append((pub, data))

    def again(self) -> int:
        """Put every kept message again, oldest first; returns how many."""
        kept = list(self._ring)
        for pub, data in kept:
            pub.put(data, attachment=RESEND)
        return len(kept)


class HubWatch:
    """The hub's death and return, and the run's roles that are up, from liveliness.

    `wake` is called (on Zenoh's thread: it must only hand off) whenever a resend is due.
    """

    def __init__(
        self, session: zenoh.Session, run_id: str, wake: Callable[[], None] | None = None
    ) -> None:
        self._prefix = names.alive(run_id, "")
        self._wake = wake
        self._lock = threading.Lock()
        self.up: set[str] = set()
        self.lost_at: float | None = None  # when the hub's token went (None: never)
        self.back_at: float | None = None  # when it came back after that
        self._due = False
        self._sub = session.liveliness().declare_subscriber(
            names.alive(run_id, "**"), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        role = str(sample.key_expr)[len(self._prefix) :]
        now = time.monotonic()
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.up.add(role)
                if role == HUB and self.lost_at is not None:
                    self.back_at = now
                due = self._recovering(now)
                self._due = self._due or due
            else:
                self.up.discard(role)
                if role == HUB:
                    self.lost_at, self.back_at = now, None
                due = False
        if due and self._wake is not None:
            self._wake()

    def _recovering(self, now: float) -> bool:
        if self.lost_at is None:
            return False
        return self.back_at is None or now - self.back_at < RECOVER_S

    @property
    def down(self) -> bool:
        """True from the hub's token going until it is back."""
        return self.lost_at is not None and self.back_at is None

    def recovering(self, now: float | None = None) -> bool:
        """True from the hub's loss until RECOVER_S after its return."""
        with self._lock:
            return self._recovering(time.monotonic() if now is None else now)

    def resend_due(self) -> bool:
        """True once after each token that came back while recovering (then False)."""
        with self._lock:
            due, self._due = self._due, False
            return due

    def undeclare(self) -> None:
        """Stop watching."""
        self._sub.undeclare()
