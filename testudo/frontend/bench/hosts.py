"""The hosts figures: formation-wedge on three hosts (`testudo run --hosts`, docs/hosts.md).

The file is formation-wedge with HOSTS: the leader on the hub's host, followers 1-3 on a
2 Mbit/s link, 4-6 on a 0.5 Mbit/s one, no attack. `hosts_lockstep_steps_per_s` is its
lockstep rate beside the same file on loopback in the same bench run;
`hosts_realtime_latency_ms_p99` the worst host's p99 latency at a 20 ms period beside the
loopback figure of the real-time section. Both need root (network namespaces): None without.
The figures carry the machine's load: the 2 cores are shared.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from testudo.analysis.reader import read_run
from testudo.analysis.timing import timing_report
from testudo.frontend.bench import realtime, runs
from testudo.frontend.bench.figure import Context, Figure
from testudo.frontend.bench.runtime import workdir
from testudo.model.scenario import shipped_dir
from testudo.network import netns

HOSTS = """
[[hosts]]
name = "ground"
agents = [0]
[[hosts]]
name = "wing-a"
agents = [1, 2, 3]
link = { rate_mbit = 2.0, queue_kb = 32 }
[[hosts]]
name = "wing-b"
agents = [4, 5, 6]
link = { rate_mbit = 0.5 }
"""
STEPS = {False: 300, True: 60}
REALTIME_S = {False: 3.0, True: 1.0}
PERIOD_MS = 20.0


def _measure(ctx: Context) -> dict[str, Any] | None:
    if "hosts" in ctx.cache:
        return ctx.cache["hosts"]
    if not netns.can_admin():
        ctx.cache["hosts"] = None
        return None
    work = workdir(ctx)
    path = work / "formation-wedge-hosts.toml"
    clean = realtime._no_attack(shipped_dir() / "formation-wedge.toml", work)
    path.write_text(clean.read_text() + HOSTS)
    n = STEPS[ctx.quick]
    loop = runs.timed_run(path, work / "hosts-loopback", steps=n, per_proc=1, agents=7)
    on = runs.timed_run(path, work / "hosts-lockstep", steps=n, per_proc=1, agents=7,
                        extra=("--hosts",))  # fmt: skip
    rt_steps = round(REALTIME_S[ctx.quick] * 1e3 / PERIOD_MS)
    out = work / "hosts-realtime"
    runs.timed_run(path, out, steps=rt_steps, per_proc=1, agents=7,
                   extra=("--hosts", "--realtime", "--speed", repr(100.0 / PERIOD_MS)))  # fmt: skip
    t = timing_report(read_run(out / "run.mcap"))
    ctx.cache["hosts"] = {"loopback": dataclasses.asdict(loop), "hosts": dataclasses.asdict(on),
                          "per_host": t["per_host"], "late_rate": t["late_rate"],
                          "realtime_steps": rt_steps}  # fmt: skip
    return ctx.cache["hosts"]


def hosts_lockstep_steps_per_s(ctx: Context) -> Figure | None:
    """Lockstep steps/s of formation-wedge on three hosts; baseline: the file on loopback."""
    m = _measure(ctx)
    if m is None:
        return None
    on, loop = m["hosts"]["steps_per_s"], m["loopback"]["steps_per_s"]
    return Figure(value=on, unit="steps/s", baseline=loop,
                  baseline_name="the same file on loopback, same bench run", ratio=on / loop,
                  note=f"{m['hosts']['steps']} steps, links 2 and 0.5 Mbit/s")  # fmt: skip


def hosts_realtime_latency_ms_p99(ctx: Context) -> Figure | None:
    """The worst host's p99 latency at a 20 ms period on three hosts; baseline: the worst
    link's p99 of formation-wedge on loopback at 20 ms (the real-time section)."""
    m = _measure(ctx)
    if m is None:
        return None
    worst = max((h for h in m["per_host"] if h["latency_ms_p99"] is not None),
                key=lambda h: h["latency_ms_p99"])  # fmt: skip
    base = realtime._runs(ctx)[PERIOD_MS]["latency_ms_p99"]
    missing = ", ".join(f"{h['host']}: {h['missing_rate']:.2f}" for h in m["per_host"])
    return Figure(
        value=worst["latency_ms_p99"],
        unit="ms",
        baseline=base,
        baseline_name="loopback at 20 ms, same bench run",
        ratio=worst["latency_ms_p99"] / base,
        note=f"host {worst['host']}, {m['realtime_steps']} steps, late rate "
        f"{m['late_rate']:.3f}; missing per host {missing}",
    )
