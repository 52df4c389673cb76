"""The callback-to-loop hand-off (network/handoff.py): order, wake-ups, and a timed get that
returns even when the deadline passes inside it (CPython's SimpleQueue then waits forever)."""

from __future__ import annotations

import itertools
import os
import queue
import signal
import subprocess
import sys
import threading
import time

import pytest

from testudo.network import handoff
from testudo.network.handoff import Handoff


def in_thread(fn, timeout: float = 10.0):
    """fn() on another thread; its result, or a failure if it has not returned by then."""
    out: list = []
    t = threading.Thread(target=lambda: out.append(_outcome(fn)), daemon=True)
    t.start()
    t.join(timeout)
    assert not t.is_alive(), f"still waiting after {timeout:g} s"
    kind, value = out[0]
    if kind == "raised":
        raise value
    return value


def _outcome(fn):
    try:
        return ("returned", fn())
    except BaseException as exc:  # handed to the test's thread
        return ("raised", exc)


def test_a_deadline_passed_inside_get_is_empty_not_an_endless_wait(monkeypatch) -> None:
    # The process is held up between get's two clock readings: what is left is exactly -1 s,
    # which a lock takes for "wait forever" (SimpleQueue's hang, made certain).
    readings = itertools.chain([100.0], itertools.repeat(100.0 + 0.005 + 1.0))
    monkeypatch.setattr(handoff, "monotonic", lambda: next(readings))
    q: Handoff[int] = Handoff()
    q.put(1)
    assert q.get(0.005) == 1  # the put/get pair that leaves SimpleQueue's lock free
    with pytest.raises(queue.Empty):
        in_thread(lambda: q.get(0.005))


def test_an_item_put_while_the_deadline_passes_is_still_returned(monkeypatch) -> None:
    q: Handoff[str] = Handoff()
    readings = iter([0.0, 2.0])

    def late_clock() -> float:
        t = next(readings)
        if t == 2.0:
            q.put("late")  # arrives as the wait runs out
        return t

    monkeypatch.setattr(handoff, "monotonic", late_clock)
    assert in_thread(lambda: q.get(1.0)) == "late"


def test_every_item_of_many_producers_arrives_once_in_each_producers_order() -> None:
    q: Handoff[tuple[int, int]] = Handoff()
    producers, each = 4, 5000
    go = threading.Event()

    def produce(p: int) -> None:
        go.wait()
        for i in range(each):
            q.put((p, i))

    threads = [threading.Thread(target=produce, args=(p,)) for p in range(producers)]
    for t in threads:
        t.start()
    go.set()
    got = [q.get(10.0) for _ in range(producers * each)]
    for t in threads:
        t.join()
    for p in range(producers):
        assert [i for pp, i in got if pp == p] == list(range(each))
    assert q.empty()
    with pytest.raises(queue.Empty):
        q.get(0.01)
    with pytest.raises(queue.Empty):
        q.get_nowait()


def test_a_waiting_get_is_woken_by_a_put() -> None:
    q: Handoff[str] = Handoff()
    waiting = threading.Event()

    def consumer() -> str:
        waiting.set()
        return q.get(30.0)

    out: list[str] = []
    t = threading.Thread(target=lambda: out.append(consumer()), daemon=True)
    t.start()
    assert waiting.wait(10.0)
    q.put("wake")
    t.join(10.0)
    assert out == ["wake"]


STALLED = """
import queue, sys
from testudo.network.handoff import Handoff
q = Handoff()
print("ready", flush=True)
for _ in range(int(sys.argv[1])):
    q.put(1)
    q.get(1.0)
    try:
        q.get(1e-6)
    except queue.Empty:
        pass
print("done", flush=True)
"""


@pytest.mark.process
@pytest.mark.skipif(sys.platform == "win32", reason="SIGSTOP")
def test_timed_gets_of_a_process_stopped_again_and_again_all_return() -> None:
    # The way the run's clock hung: a process held up inside a microsecond get. Stopped for
    # 0.5 ms every 1.2 ms, SimpleQueue hung here within seconds (3.11.7, 3.12.1).
    child = subprocess.Popen([sys.executable, "-c", STALLED, "200000"], stdout=subprocess.PIPE,
                             text=True)  # fmt: skip
    try:
        assert child.stdout is not None and child.stdout.readline() == "ready\n"
        deadline = time.monotonic() + 120.0
        stops = 0
        while child.poll() is None and time.monotonic() < deadline:
            os.kill(child.pid, signal.SIGSTOP)
            time.sleep(0.0005)  # the stall being made, not a wait for an event
            os.kill(child.pid, signal.SIGCONT)
            stops += 1
            time.sleep(0.0007)
        assert child.poll() is not None, f"hung after {stops} stops"
        assert child.stdout.read() == "done\n" and child.returncode == 0
        assert stops > 100, "the child finished before it was stopped often"
    finally:
        child.kill()
        child.wait()
