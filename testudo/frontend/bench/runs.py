"""Timed `testudo run`s for the bench: steady-state steps/s from the recording, peak memory.

A run is `testudo run SCENARIO --no-dashboard --quiet` in a child process (proxy, clock,
recorder, router, agent processes: the real thing, credentials and ACL included). Its rate is
read back from run.mcap: the recorder stamps every proxy/step record on receipt, and the
steady-state rate is (k_b - k_a) / (t_b - t_a) over the steps after the first WARM fraction
(start-up excluded: imports, sessions, liveliness). Peak memory is the largest sum of RSS over
the launcher and all its descendants, sampled every 0.1 s.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import psutil
from mcap.reader import make_reader

from testudo.agents.simulate import run_once
from testudo.analysis.reader import read_run
from testudo.frontend.bench.fleet import write_fleet
from testudo.frontend.run_processes import default_per_process
from testudo.model.scenario import load_scenario, shipped_dir

WARM = 0.1  # leading fraction of the steps left out of the steady-state rate
RUN_TIMEOUT_S = 600.0


@dataclasses.dataclass(frozen=True)
class RunTiming:
    """What one benchmarked `testudo run` took: its size, its steps and the rates read from
    its record.
    """

    agents: int
    processes: int
    steps: int
    steps_recorded: int  # proxy/step records in run.mcap (the rate's data)
    steps_per_s: float
    startup_s: float
    wall_s: float
    peak_rss_mib: float
    # messages per per-agent stream in run.mcap ("state", "packet", "inbox"), and how many a
    # run of these steps makes (the recorder kept up when they are equal)
    recorded: dict[str, int] = dataclasses.field(default_factory=dict)
    expected: dict[str, int] = dataclasses.field(default_factory=dict)


def per_process(agents: int) -> int:
    """Agents per agent process: what `testudo run` chooses when not told (the launcher's
    default packing, from the fleet's size and this machine's cores)."""
    return default_per_process(agents, os.cpu_count() or 1)


def steady_rate(stamps_ns: dict[int, int], warm: float = WARM) -> float:
    """Steps/s between the first step after the warm-up and the last (receipt stamps, ns)."""
    ks = sorted(stamps_ns)
    if len(ks) < 3:
        raise ValueError(f"{len(ks)} steps recorded: too few for a rate")
    a = ks[min(int(len(ks) * warm), len(ks) - 2)]
    b = ks[-1]
    return (b - a) / ((stamps_ns[b] - stamps_ns[a]) / 1e9)


def proxy_step_stamps(mcap: Path) -> dict[int, int]:
    """step -> log_time of its proxy/step record (the complete steps of the run)."""
    return dict(enumerate(read_run(mcap).step_log_ns.tolist()))


def timed_run(
    scenario: Path, out: Path, *, steps: int, per_proc: int, agents: int, extra: tuple = ()
) -> RunTiming:
    """One `testudo run` to the end; raises RuntimeError with its output if it fails."""
    argv = [sys.executable, "-P", "-m", "testudo", "run", str(scenario), "--out", str(out),
            "--steps", str(steps), "--agents-per-process", str(per_proc),
            "--no-dashboard", "--quiet", *extra]  # fmt: skip
    t0_ns, t0 = time.time_ns(), time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    log = out / "launcher.log"  # a file, not a pipe: the summary has a line per agent
    with open(log, "wb") as f:
        proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT)
    peak = 0
    try:
        top = psutil.Process(proc.pid)
        while proc.poll() is None:
            rss = 0
            with contextlib.suppress(psutil.Error):  # a child may exit while we look
                for p in [top, *top.children(recursive=True)]:
                    with contextlib.suppress(psutil.Error):
                        rss += p.memory_info().rss
            peak = max(peak, rss)
            try:
                proc.wait(timeout=0.1)  # the sampling period
            except subprocess.TimeoutExpired:
                if time.perf_counter() - t0 > RUN_TIMEOUT_S:
                    msg = f"testudo run {scenario} did not end in {RUN_TIMEOUT_S:g} s"
                    raise RuntimeError(msg) from None
    finally:
        if proc.poll() is None:
            proc.terminate()  # the launcher stops its children in order
            proc.wait(timeout=30)
    wall = time.perf_counter() - t0
    text = log.read_text(errors="replace")
    if proc.returncode != 0:
        raise RuntimeError(f"testudo run {scenario} exited {proc.returncode}: {text[-800:]}")
    stamps = proxy_step_stamps(out / "run.mcap")
    sc = load_scenario(scenario, realtime="--realtime" in extra).with_overrides(steps=steps)
    followers = sum(1 for i in sc.agent_ids if sc.in_neighbours(i))
    if len(stamps) < 0.9 * steps:  # the recorder may miss the very last records at N = 1000
        raise RuntimeError(f"{len(stamps)} of {steps} proxy steps recorded")
    return RunTiming(
        agents=agents,
        processes=math.ceil(agents / per_proc),
        steps=steps,
        steps_recorded=len(stamps),
        steps_per_s=steady_rate(stamps),
        startup_s=(min(stamps.values()) - t0_ns) / 1e9,
        wall_s=wall,
        peak_rss_mib=peak / 2**20,
        recorded=stream_counts(out / "run.mcap"),
        expected={"state": agents * steps, "packet": agents * steps, "inbox": followers * steps},
    )


def stream_counts(mcap: Path) -> dict[str, int]:
    """Messages per per-agent stream in a run's file, from its summary's statistics."""
    with open(mcap, "rb") as f:
        summary = make_reader(f).get_summary()
    out = {"state": 0, "packet": 0, "inbox": 0}
    if summary is None or summary.statistics is None:
        return out
    counts = summary.statistics.channel_message_counts
    for cid, ch in summary.channels.items():
        stream = ch.topic.rsplit("/", 1)[-1]
        if stream in out and "/agent/" in ch.topic:
            out[stream] += counts.get(cid, 0)
    return out


def fleet_run(followers: int, workdir: Path, *, steps: int, per_proc: int | None = None):
    """A timed run of the fleet of `followers` followers (testudo/frontend/bench/fleet.py)."""
    workdir.mkdir(parents=True, exist_ok=True)
    path = write_fleet(followers, workdir / f"fleet-{followers}.toml", steps=steps)
    agents = followers + 1
    k = per_proc or per_process(agents)
    out = workdir / f"run-{followers}-k{k}"
    return timed_run(path, out, steps=steps, per_proc=k, agents=agents)


def maths_rate(followers: int, workdir: Path, *, steps: int = 6) -> float:
    """Steps/s of the fleet's own maths on one core: `agents.simulate.run_once` (every
    AgentCore's sense, act and advance, the attack and the delivery, in one process, no
    messaging), timed from its first step's end to its last's."""
    workdir.mkdir(parents=True, exist_ok=True)
    sc = load_scenario(write_fleet(followers, workdir / f"maths-{followers}.toml", steps=steps))
    stamps: list[float] = []
    run_once(sc, on_step=lambda _rec: stamps.append(time.perf_counter()))
    return (len(stamps) - 1) / (stamps[-1] - stamps[0])


def cyclic_run(workdir: Path, *, steps: int, proxy_in_hub: bool = False) -> RunTiming:
    """A timed run of the shipped formation-wedge: the paper's graph, with its cycles 1 <-> 2 and
    4 <-> 5 (every step of an agent on a cycle waits for a round trip through the proxy); with
    `proxy_in_hub`, the hub's process hosts the proxy (`run --proxy-in-hub`)."""
    path = shipped_dir() / "formation-wedge.toml"
    agents = len(load_scenario(path).agents)
    out = workdir / f"run-wedge{'-hub' if proxy_in_hub else ''}"
    extra = ("--proxy-in-hub",) if proxy_in_hub else ()
    return timed_run(path, out, steps=steps, per_proc=1, agents=agents, extra=extra)


def startup_wall(workdir: Path) -> tuple[float, int]:
    """(wall seconds, processes) of `testudo run formation-wedge --steps 1 --no-dashboard`: the
    launcher, hub, proxy, clock, recorder and one process per agent, from exec to exit."""
    path = shipped_dir() / "formation-wedge.toml"
    out = workdir / f"startup-{time.time_ns()}"
    argv = [sys.executable, "-P", "-m", "testudo", "run", str(path), "--out", str(out),
            "--steps", "1", "--no-dashboard", "--quiet"]  # fmt: skip
    t0 = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"testudo run --steps 1 exited {done.returncode}: {done.stderr[-800:]}")
    return wall, 5 + len(load_scenario(path).agents)


def baseline_startup(processes: int) -> float:
    """Wall seconds for `processes` interpreters, started together, that import zenoh and numpy
    and exit: what any Python role costs before testudo's own imports."""
    argv = [sys.executable, "-P", "-c", "import numpy, zenoh"]
    t0 = time.perf_counter()
    procs = [subprocess.Popen(argv) for _ in range(processes)]
    codes = [p.wait(timeout=RUN_TIMEOUT_S) for p in procs]
    if any(codes):
        raise RuntimeError(f"import numpy, zenoh exited {codes}")
    return time.perf_counter() - t0
