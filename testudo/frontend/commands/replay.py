"""`testudo replay`: the dashboard on recorded runs, with a `Step` slider, Play and Pause."""

from __future__ import annotations

import os
import re
import signal
import sys
import threading
from pathlib import Path
from typing import Annotated

import tyro

from testudo.analysis.reader import RunData, read_run
from testudo.dashboard.replay import ReplayApp
from testudo.frontend.errors import UsageError

RunPaths = Annotated[tuple[Path, ...], tyro.conf.Positional, tyro.conf.arg(metavar="RUN.mcap")]
_SEGMENT = re.compile(r"^(.*)\.\d+\.mcap$")
_URL = re.compile(r"^dashboard: http://[^\s]*:(\d+)\s*$", re.M)


def interactive() -> bool:
    """Someone can press Ctrl-C: a terminal on stdin, and not CI (CI=true)."""
    if os.environ.get("CI", "").strip().lower() in ("true", "1", "yes"):
        return False
    return sys.stdin is not None and sys.stdin.isatty()


def dashboard_port(run_dir: Path) -> int | None:
    """The port the run's own dashboard served on (its URL line in DIR/logs/dashboard.log)."""
    try:
        m = _URL.search((Path(run_dir) / "logs" / "dashboard.log").read_text(errors="replace"))
    except OSError:
        return None
    return int(m.group(1)) if m else None


def group_runs(paths: tuple[Path, ...]) -> list[list[Path]]:
    """The runs among `paths`: a folder is one run; run.mcap and its segments run.001.mcap,
    ... given together are one run; any other file is a run of its own."""
    groups: dict[tuple[Path, str], list[Path]] = {}
    for p in paths:
        p = Path(p)
        if p.is_dir():
            groups[(p, "")] = [p]
            continue
        m = _SEGMENT.match(p.name)
        base = m.group(1) if m else p.name.removesuffix(".mcap")
        groups.setdefault((p.parent, base), []).append(p)
    return list(groups.values())


def replay(
    runs: RunPaths,
    /,
    *,
    port: int = 8080,
    host: str = "127.0.0.1",
    speed: float | None = None,
    fps: float = 20.0,
    serve_for: float = 0.0,
    after_run: bool = False,
) -> int:
    """Replay recorded runs in the dashboard; several runs are overlaid, one colour each.

    Prints one line "replay: http://127.0.0.1:PORT" once it serves, then runs until
    interrupted (Ctrl-C or SIGTERM).

    Args:
        runs: run.mcap files, a run's folder, or a run's recorder segments (run.mcap,
            run.001.mcap, ...); each run is overlaid on the first.
        port: Web port (0 = a free port; a taken port moves to the next free one).
        host: Address to serve on (loopback by default).
        speed: Steps per second of Play (default: the recorded run's own pace).
        fps: Frames drawn per second at most.
        serve_for: Stop after this many seconds (0 = until interrupted).
        after_run: take over the port of the run's own dashboard (from RUN/logs/), so the
            open page goes on with the replay (`make demo`); ends at once with CI=true or
            when stdin is no terminal, since nobody could press Ctrl-C.
    """
    if not runs:
        raise UsageError("replay: give at least one run file or folder")
    if not 0 <= port <= 65535:
        raise UsageError(f"--port: {port} is not a TCP port (0-65535)")
    if speed is not None and speed <= 0:
        raise UsageError(f"--speed: must be positive, got {speed:g}")
    if fps <= 0:
        raise UsageError(f"--fps: must be positive, got {fps:g}")
    if after_run:
        if not interactive():
            print(f"replay: skipped (CI or no terminal); later: testudo replay {runs[0]}")
            return 0
        port = dashboard_port(runs[0]) or port
    data: list[RunData] = []
    for group in group_runs(runs):
        run = read_run(group)
        for w in run.warnings:
            print(f"testudo: warning: {w}", flush=True)
        data.append(run)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with ReplayApp(data, host=host, port=port, fps=fps, speed=speed) as app:
        print(f"replay: http://{host}:{app.port}", flush=True)
        if after_run:
            print("the run is over: the dashboard replays it (Ctrl-C ends)", flush=True)
        stop.wait(serve_for if serve_for > 0 else None)
    return 0
