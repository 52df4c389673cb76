"""Shared scaffolding: paths, waiting on a condition, the headless browser, a scenario text,
and a hub with two client sessions.

Test modules import the plain names (`from conftest import ROOT, wait_for`); the fixtures
(`browser`, `hub_clients`, `scenario_dir`) reach every test by name.
"""

from __future__ import annotations

import platform
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

import numpy as np
import pytest
import zenoh
from hypothesis import settings
from legacy_reader import assert_reads_alike

import testudo
from testudo.network.session import Endpoints, free_port, open_session

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"

# Debian's Chromium, driven by playwright (no browser download); software WebGL.
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]

T = TypeVar("T")

# No per-example time limit: hypothesis's deadline is a timing bound, and this 2-core machine
# is shared (a loaded run took 9.5 s for one packet round-trip example).
settings.register_profile("shared-machine", deadline=None)
settings.load_profile("shared-machine")


def wait_for(cond: Callable[[], T], timeout: float = 10.0, poll: float = 0.02) -> T:
    """Poll `cond` until it returns something truthy, or until the deadline.

    Args:
        cond: the condition, called with no argument.
        timeout: the deadline, in seconds from now.
        poll: the pause between two calls, in seconds (polling a condition with a deadline,
            not synchronisation).

    Returns:
        The first truthy value of `cond`, or its last (falsy) value at the deadline: callers
        write `assert wait_for(...), what`.
    """
    deadline = time.monotonic() + timeout
    while not (got := cond()):
        if time.monotonic() > deadline:
            return got
        time.sleep(poll)
    return got


def plane_text(*, steps: int, window: tuple[int, int]) -> str:
    """A scenario of single integrators in the plane, as TOML text.

    A = B = C = I (2 x 2), stable with G = 0.3 I; four agents on a diamond, a Bernoulli DoS
    with burst bound d = 3, and follower 3 cut off over `window` (an attack window beyond the
    burst bound). The compensation is the placeholder `COMP`, for the caller to replace.

    Args:
        steps: the run's steps.
        window: (start, stop) of follower 3's attack window, in steps.
    """
    start, stop = window
    return f"""
name = "plane"
[run]
steps = {steps}
dt = 0.1
seed = 7
[dynamics]
A = [[1.0, 0.0], [0.0, 1.0]]
B = [[1.0, 0.0], [0.0, 1.0]]
C = [[1.0, 0.0], [0.0, 1.0]]
input_delay = 1
output_delay = 1
Q = [[1e-4, 0.0], [0.0, 1e-4]]
R = [[1e-4, 0.0], [0.0, 1e-4]]
[leader]
x0 = [0.0, 0.0]
input = [0.05, 0.02]
[[followers]]
x0 = [1.0, 2.0]
gain = [[0.3, 0.0], [0.0, 0.3]]
offset = [-1.0, 1.0]
[[followers]]
x0 = [-2.0, 1.0]
gain = [[0.3, 0.0], [0.0, 0.3]]
offset = [-1.0, -1.0]
[[followers]]
x0 = [0.5, -1.5]
gain = [[0.3, 0.0], [0.0, 0.3]]
offset = [-2.0, 0.0]
[topology]
edges = [[0, 1], [0, 2], [1, 3], [2, 3]]
[attack]
probability = 0.3
max_burst = 3
windows = [{{agents = [3], start = {start}, stop = {stop}}}]
[view]
position = [0, 1]
[protocol]
compensation = "COMP"
"""


# A test that starts a process or opens a Zenoh session carries one of these marks, so that
# `make check` (-m "not zenoh and not browser and not slow and not process") starts none.
PROCESS_MARKS = frozenset({"zenoh", "browser", "slow", "process"})
# platform.processor() runs `uname -p` once per interpreter and keeps it: run it here, before
# the guard below, or the first test that asks (`testudo bench`'s machine line) is refused.
platform.processor()


@pytest.fixture(autouse=True)
def _processes_only_where_marked(request: pytest.FixtureRequest, monkeypatch) -> None:
    """Fail an unmarked test that starts a process or opens a Zenoh session."""
    if PROCESS_MARKS & {m.name for m in request.node.iter_markers()}:
        return
    where = request.node.nodeid

    def refuse(*_args, **_kwargs):
        pytest.fail(f"{where} starts a process or a Zenoh session: mark it `zenoh` or `process`")

    monkeypatch.setattr(subprocess.Popen, "__init__", refuse)
    monkeypatch.setattr(zenoh, "open", refuse)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "read_alike_skip(NAME, ...): records that _records_read_alike leaves out (the test "
        "leaves their shape in a smaller record)",
    )


@pytest.fixture(autouse=True)
def _records_read_alike(request):
    """Every record a test leaves in its tmp_path reads the same with the streamed reader as
    with the reader before it (tests/legacy_reader.py): each file alone, and each folder of
    several segments of one stem as one run. A test marked read_alike_skip(NAME, ...) leaves
    the records of those names out: a large one whose shape it leaves in a smaller record."""
    tmp = request.getfixturevalue("tmp_path") if "tmp_path" in request.fixturenames else None
    yield
    if tmp is None:
        return
    skip = {name for m in request.node.iter_markers("read_alike_skip") for name in m.args}
    files = sorted(f for f in tmp.rglob("*.mcap") if f.name not in skip)
    for f in files:
        assert_reads_alike(f, analysis=False)
    for folder in sorted({f.parent for f in files}):
        here = list(folder.glob("*.mcap"))
        # segments of one run: run.mcap, run.001.mcap, ... (other files are other runs)
        if len(here) > 1 and len({f.name.split(".")[0] for f in here}) == 1:
            assert_reads_alike(folder, analysis=False)


@pytest.fixture
def scenario_dir() -> Path:
    return SCENARIOS


@pytest.fixture(scope="module")
def browser() -> Iterator:
    """Headless Chromium for one test module (a playwright `Browser`)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def hub_clients():
    """Two client sessions of a router of their own on a fresh loopback port."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    hub = open_session(Endpoints(listen=(ep,), mode="router"))
    clients = [open_session(Endpoints(connect=(ep,))) for _ in range(2)]
    yield clients
    for s in [*clients, hub]:
        s.close()


def witness_rate(sc, period: int) -> float:
    """The growth per step of a written worst-case witness, run without noise for 60 periods:
    the slope of log ||e|| over the later half's period starts (checked against rho_low)."""
    steps = 60 * period
    ms = testudo.simulate(sc.with_overrides(steps=steps), runs=1, frame="leader").ms[0]
    late = np.log(ms[steps // 2 :: period])
    return float(np.exp(np.polyfit(np.arange(len(late)) * period, late, 1)[0] / 2))
