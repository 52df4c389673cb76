"""The draw thread of a dashboard: a frame whenever what is shown has moved, at most `fps` a
second.

The live dashboard (dashboard/app.py) and the replay (dashboard/replay.py) both draw through a
:class:`FrameLoop`. Each thing shown carries a version that grows with every change; the loop
wakes every 1/fps seconds, skips the wake-up when the version is the one last drawn, else takes
what to draw and draws it. A frame that fails is counted and said once; the later frames are
drawn as usual. Tests and screenshots wait for a version with :meth:`FrameLoop.wait_drawn`.
:class:`FramedApp` is what the two apps share around it: their web server's address, the
frame counts and the `with` block.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Generic, Self, TypeVar

import viser

T = TypeVar("T")


class FrameLoop(Generic[T]):
    """A thread that draws at most `fps` frames a second, only when the version moved.

    Args:
        name: the thread's name, and the prefix of the line that says a frame failed.
        fps: the most frames a second.
        current: the version of what is shown now (cheap: called at every wake-up).
        take: (its version, what to draw), called once a frame is due.
        draw: draws what `take` gave.
        before: called at every wake-up first (the replay's player moves its step there).
        drawn: the version that counts as drawn before the first frame.
    """

    def __init__(
        self,
        name: str,
        fps: float,
        *,
        current: Callable[[], int],
        take: Callable[[], tuple[int, T]],
        draw: Callable[[T], None],
        before: Callable[[], None] | None = None,
        drawn: int = -1,
    ) -> None:
        self.name, self.period = name, 1.0 / fps
        self._current, self._take, self._draw, self._before = current, take, draw, before
        self.frames = 0
        self.failed_frames = 0
        self.drawn_version = drawn
        self._drawn = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name)

    def start(self) -> None:
        """Start drawing (once everything the frames read exists)."""
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            if self._before is not None:
                self._before()
            if self._current() == self.drawn_version:
                continue
            version, what = self._take()
            try:
                self._draw(what)
            except Exception as exc:  # keep drawing later frames; say what went wrong once
                self.failed_frames += 1
                if self.failed_frames == 1:
                    print(f"{self.name}: frame failed: {exc!r}", flush=True)
            self.frames += 1
            with self._drawn:
                self.drawn_version = version
                self._drawn.notify_all()

    def wait_drawn(self, version: int, timeout: float) -> bool:
        """Block until a frame of version >= `version` was drawn.

        Args:
            version: the version to wait for.
            timeout: the most seconds to wait.

        Returns:
            Whether such a frame was drawn in time.
        """
        with self._drawn:
            return self._drawn.wait_for(lambda: self.drawn_version >= version, timeout)

    def stop(self) -> None:
        """Stop drawing: the frame under way ends, no other starts."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)


class FramedApp:
    """The part the live dashboard and the replay share: a viser server and a FrameLoop.

    A subclass sets `server` and `_frames` and defines `close` (stop the loop first).
    """

    server: viser.ViserServer
    _frames: FrameLoop

    @property
    def port(self) -> int:
        """The web server's TCP port."""
        return self.server.get_port()

    @property
    def url(self) -> str:
        """The app's address, http://127.0.0.1:<port>."""
        return f"http://127.0.0.1:{self.port}"

    @property
    def frames(self) -> int:
        """Frames drawn so far."""
        return self._frames.frames

    @property
    def failed_frames(self) -> int:
        """Frames whose drawing raised (the first is said on stdout)."""
        return self._frames.failed_frames

    def wait_drawn(self, version: int, timeout: float) -> bool:
        """Block until a frame of version >= `version` was drawn (tests, screenshots).

        Args:
            version: the version to wait for (the store's, or the replay's).
            timeout: the most seconds to wait.
        """
        return self._frames.wait_drawn(version, timeout)

    def close(self) -> None:
        """Stop drawing and free what the app holds."""
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
