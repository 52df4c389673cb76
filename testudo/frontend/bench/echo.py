"""The other end of the bench's Zenoh baselines, run as `python -m testudo.frontend.bench.echo
SPEC`.

SPEC is one JSON object: {"mode": "echo" | "count", "session": {connect, listen, mode},
"sub": KEY, "pub": KEY (echo), "count": N (count), "timeout": S}.

- echo: every sample on `sub` is put again on `pub` from the Zenoh callback itself (no
  thread hand-off: the cheapest relay Python can be), until SIGTERM or stdin closes;
- count: receipt times of the first and last of N samples on `sub`; prints them as JSON.

It imports only zenoh and network/session (no scipy: it starts in a fraction of a second) and
prints "ready" once its subscriber is declared.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

from testudo.network.session import Endpoints, open_session, reliable_publisher


def main(spec: dict) -> int:
    """One side of the bench's echo measurement, as a process: opens its session and answers.

    Args:
        spec: the session's endpoints and what to measure (JSON, from the bench).

    Returns:
        The exit status.
    """
    s = spec["session"]
    ep = Endpoints(connect=tuple(s.get("connect", ())), listen=tuple(s.get("listen", ())),
                   mode=s.get("mode", "client"))  # fmt: skip
    session = open_session(ep)
    done = threading.Event()
    try:
        if spec["mode"] == "echo":
            pub = reliable_publisher(session, spec["pub"])
            sub = session.declare_subscriber(spec["sub"], lambda sm: pub.put(sm.payload.to_bytes()))
            print("ready", flush=True)
            sys.stdin.read()  # the parent closes stdin (or dies) to stop us
            sub.undeclare()
            return 0
        want = int(spec["count"])
        seen = {"n": 0, "first": None, "last": None}

        def on_sample(_sm) -> None:
            now = time.perf_counter()
            seen["first"] = seen["first"] or now
            seen["n"] += 1
            seen["last"] = now
            if seen["n"] >= want:
                done.set()

        sub = session.declare_subscriber(spec["sub"], on_sample)
        print("ready", flush=True)
        done.wait(float(spec.get("timeout", 60.0)))
        sub.undeclare()
        span = (seen["last"] or 0.0) - (seen["first"] or 0.0)
        print(json.dumps({"received": seen["n"], "span_s": span}), flush=True)
        return 0
    finally:
        session.close()


if __name__ == "__main__":
    code = main(json.loads(sys.argv[1]))
    sys.stdout.flush()
    os._exit(code)  # a Zenoh session can hang interpreter exit (platform facts)
