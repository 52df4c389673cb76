"""A TCP port of the machine's loopback forwarded to a port of a network namespace's loopback.

The dashboard of a run on hosts serves on the first host's `127.0.0.1`, which the machine's
own namespace cannot reach. :class:`Forward` listens on the machine's `127.0.0.1` and, for
each connection, opens one to the namespace's `127.0.0.1:PORT` and copies the bytes both
ways (a web page and its websocket alike). A socket belongs to the network namespace its
creating thread was in, and `setns(2)` moves only the calling thread: the connection is made
by a short-lived thread that enters the namespace first. No address is added anywhere.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import socket
import threading
from pathlib import Path

CLONE_NEWNET = 0x40000000  # setns(2): the descriptor is a network namespace
NETNS_DIR = Path("/run/netns")  # where `ip netns add` mounts each named namespace
CHUNK = 65536
CONNECT_S = 5.0


def connect_in(namespace: str, port: int, *, timeout: float = CONNECT_S) -> socket.socket:
    """A TCP connection to `127.0.0.1:port` inside the named network namespace.

    Raises:
        OSError: the namespace is gone, setns is refused (not root), or nobody listens.
    """
    out: list[socket.socket | BaseException] = []

    def enter_and_connect() -> None:
        try:
            with open(NETNS_DIR / namespace, "rb") as ns:
                libc = ctypes.CDLL(None, use_errno=True)
                if libc.setns(ns.fileno(), CLONE_NEWNET) != 0:
                    err = ctypes.get_errno()
                    raise OSError(err, f"setns({namespace}): {os.strerror(err)}")
            out.append(socket.create_connection(("127.0.0.1", port), timeout=timeout))
        except BaseException as exc:  # handed to the caller's thread
            out.append(exc)

    thread = threading.Thread(target=enter_and_connect, name=f"netns-{namespace}", daemon=True)
    thread.start()
    thread.join()  # the thread, in the namespace, ends here; the socket stays there
    got = out[0]
    if isinstance(got, BaseException):
        raise got
    got.settimeout(None)
    return got


class Forward:
    """Listen on the machine's `127.0.0.1:listen_port` (0: a free port; a taken one falls
    back to a free one) and forward each connection to `127.0.0.1:port` in `namespace`.

    Args:
        namespace: the named network namespace (`ip netns`).
        port: the port inside it.
        listen_port: the port to try first on the machine's loopback.
    """

    def __init__(self, namespace: str, port: int, *, listen_port: int = 0) -> None:
        self.namespace, self.target = namespace, port
        self._server = _listen(listen_port)
        self.port = self._server.getsockname()[1]
        self._open: list[socket.socket] = []
        self._lock = threading.Lock()
        self._closed = False
        threading.Thread(target=self._accept, name="forward", daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._server.accept()
            except OSError:
                return  # closed
            try:
                inside = connect_in(self.namespace, self.target)
            except OSError:
                client.close()
                continue
            with self._lock:
                if self._closed:
                    client.close()
                    inside.close()
                    return
                self._open += [client, inside]
            for a, b in ((client, inside), (inside, client)):
                threading.Thread(target=_copy, args=(a, b), name="forward-copy",
                                 daemon=True).start()  # fmt: skip

    def close(self) -> None:
        """Stop listening and cut every forwarded connection (idempotent)."""
        with self._lock:
            self._closed = True
            conns, self._open = self._open, []
        self._server.close()
        for s in conns:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()


def _listen(port: int) -> socket.socket:
    for p in dict.fromkeys((port, 0)):
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            server.bind(("127.0.0.1", p))
        except OSError:
            server.close()
            continue
        server.listen(16)
        return server
    raise OSError(f"no free port on 127.0.0.1 to forward to {port}")


def _copy(src: socket.socket, dst: socket.socket) -> None:
    """Copy src to dst until src ends; then end dst's writing side."""
    try:
        while data := src.recv(CHUNK):
            dst.sendall(data)
    except OSError:
        pass
    with contextlib.suppress(OSError):
        dst.shutdown(socket.SHUT_WR)
