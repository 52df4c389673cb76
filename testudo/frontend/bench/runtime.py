"""Figures of the Zenoh runtime, each with its baseline measured in the same bench run.

- lockstep: `testudo run` of the 7-agent fleet (testudo/frontend/bench/fleet.py: 6 followers;
  its runs stay bounded under attack, so any number of steps is safe), one process per agent,
  proxy, clock, recorder, router, no dashboard; steady-state steps/s from the recording
  (testudo/frontend/bench/runs.py). Baseline: the bare peer-to-peer chain with the same HOPS
  sequential hops per step (testudo/frontend/bench/wire.py). The packed run (7 agents, 1 process)
  is in the note.
- scale: the fleets of 100 and 1000 followers, packed (runs.per_process); peak memory.
  Baseline: the 7-agent lockstep rate (the ratio shows what N costs).
- recorder and proxy: testudo/frontend/bench/wire.py.

``--quick`` shrinks every count and stands smaller fleets in for N = 100 and 1000 (the note
says which N was measured).
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from pathlib import Path
from typing import Any

from testudo.frontend.bench import runs, wire
from testudo.frontend.bench.figure import Context, Figure
from testudo.frontend.bench.fleet import write_fleet
from testudo.model.scenario import shipped_dir

QUICK = {"lockstep_steps": 300, "chain_steps": 1000, "n100": (25, 40), "n1000": (25, 40),
         "recorder_count": 50_000, "proxy_samples": 500}  # fmt: skip
FULL = {"lockstep_steps": 3000, "chain_steps": 5000, "n100": (100, 300), "n1000": (1000, 60),
        "recorder_count": 200_000, "proxy_samples": 3000}  # fmt: skip
# A stand-in for an agent's work in the floor (us of CPU a step): about an agent step's own
# cost, measured alone (docs/performance.md, "Where the cyclic run's time goes")
AGENT_WORK_US = 100


def _sizes(ctx: Context) -> dict[str, Any]:
    return QUICK if ctx.quick else FULL


def workdir(ctx: Context) -> Path:
    """The bench run's scratch folder, one temporary directory shared by every figure (kept in
    `ctx.cache`, deleted with it)."""
    if "workdir" not in ctx.cache:
        ctx.cache["_tmp"] = tmp = tempfile.TemporaryDirectory(prefix="testudo-bench-")
        ctx.cache["workdir"] = Path(tmp.name)
    return ctx.cache["workdir"]


def _lockstep(ctx: Context) -> dict[str, Any]:
    if "lockstep" not in ctx.cache:
        n = _sizes(ctx)["lockstep_steps"]
        # the chain before and after the run (the 2 cores are shared; load drifts): the faster
        # of the two is the messaging limit the ratio is taken against
        before = wire.bare_chain(_sizes(ctx)["chain_steps"])
        one = runs.fleet_run(6, workdir(ctx), steps=n, per_proc=1)
        cyclic = runs.cyclic_run(workdir(ctx), steps=n)
        hub = None if ctx.quick else runs.cyclic_run(workdir(ctx), steps=n, proxy_in_hub=True)
        wedge = shipped_dir() / "formation-wedge.toml"
        floor_run = wire.cyclic_floor(wedge, n)
        floor_work = wire.cyclic_floor(wedge, n, work_us={"agent": AGENT_WORK_US})
        floor_hub = None if ctx.quick else wire.cyclic_floor(wedge, n, proxy_in_hub=True)
        # quick: no packed run (each run costs seconds of start-up)
        packed = None if ctx.quick else runs.fleet_run(6, workdir(ctx), steps=n, per_proc=7)
        after = wire.bare_chain(_sizes(ctx)["chain_steps"])
        chain = max(before, after, key=lambda c: c["steps_per_s"])
        chain["both_steps_per_s"] = [before["steps_per_s"], after["steps_per_s"]]
        ctx.cache["lockstep"] = {
            "per_agent": dataclasses.asdict(one),
            "cyclic": dataclasses.asdict(cyclic),
            "cyclic_hub": None if hub is None else dataclasses.asdict(hub),
            "floor": floor_run,
            "floor_hub": floor_hub,
            "floor_agent_work": floor_work,
            "packed": None if packed is None else dataclasses.asdict(packed),
            "bare_chain": chain,
        }
    return ctx.cache["lockstep"]


def _vs_chain(rate: float, chain: dict[str, Any], note: str) -> Figure:
    """A steps/s figure against the bare chain of the same bench run."""
    return Figure(
        value=rate,
        unit="steps/s",
        baseline=chain["steps_per_s"],
        baseline_name=f"bare peer-to-peer chain, {chain['hops_per_step']} hops/step",
        ratio=rate / chain["steps_per_s"],
        note=note,
    )


def _in_hub(hub: dict[str, Any] | None) -> str:
    """The note's clause for the same run with the proxy in the hub (absent with --quick)."""
    return "" if hub is None else f"; proxy in the hub: {hub['steps_per_s']:.0f} steps/s"


def lockstep_steps_per_s(ctx: Context) -> Figure | None:
    """Steps/s of `testudo run` (7 agents, proxy and recorder, no dashboard); baseline: the bare
    Zenoh chain with the same number of sequential hops per step."""
    m = _lockstep(ctx)
    one, packed, chain = m["per_agent"], m["packed"], m["bare_chain"]
    also = (
        ""
        if packed is None
        else f"; all 7 agents in 1 process: {packed['steps_per_s']:.0f} steps/s"
    )
    return _vs_chain(
        one["steps_per_s"],
        chain,
        f"7 agent processes, {one['steps']} steps, start-up {one['startup_s']:.1f} s{also}",
    )


def lockstep_cyclic_steps_per_s(ctx: Context) -> Figure | None:
    """Steps/s of `testudo run` of formation-wedge (the paper's graph, with cycles; 7 agent
    processes); baseline: the bare chain of the lockstep figure."""
    m = _lockstep(ctx)
    cyc, chain, hub = m["cyclic"], m["bare_chain"], m.get("cyclic_hub")
    return _vs_chain(
        cyc["steps_per_s"],
        chain,
        f"formation-wedge (cycles 1<->2, 4<->5), 7 agent processes, {cyc['steps']} steps, "
        f"start-up {cyc['startup_s']:.1f} s{_in_hub(hub)}",
    )


def lockstep_cyclic_ratio_to_bare_chain(ctx: Context) -> Figure | None:
    """lockstep_cyclic_steps_per_s / bare_chain_steps_per_s (floor 1/5, target 1/3)."""
    m = _lockstep(ctx)
    r = m["cyclic"]["steps_per_s"] / m["bare_chain"]["steps_per_s"]
    fl = m["floor"]["steps_per_s"] / m["bare_chain"]["steps_per_s"]
    return Figure(
        value=r,
        unit="",
        baseline=1 / 3,
        baseline_name="target 1/3",
        ratio=r * 3,
        note=f"1 in {1 / r:.1f}; the floor is 1/5; the tree: 1 in "
        f"{m['bare_chain']['steps_per_s'] / m['per_agent']['steps_per_s']:.1f}; "
        f"the messaging floor alone: {fl:.2f}",
    )


def lockstep_cyclic_floor_steps_per_s(ctx: Context) -> Figure | None:
    """Steps/s of formation-wedge's processes and messages doing none of the work
    (testudo/frontend/bench/floor.py): what lockstep on the cycles can reach on this machine at
    best;
    baseline: the bare chain."""
    m = _lockstep(ctx)
    fl, chain, hub, cyc = m["floor"], m["bare_chain"], m.get("floor_hub"), m["cyclic"]
    return _vs_chain(
        fl["steps_per_s"],
        chain,
        f"{fl['processes']} processes, {fl['steps']} steps{_in_hub(hub)}; the run reaches "
        f"{cyc['steps_per_s'] / fl['steps_per_s']:.2f} of it",
    )


def lockstep_cyclic_ratio_to_floor(ctx: Context) -> Figure | None:
    """lockstep_cyclic_steps_per_s / lockstep_cyclic_floor_steps_per_s (target >= 0.6): how
    much of what its own messages allow the cyclic run reaches."""
    m = _lockstep(ctx)
    r = m["cyclic"]["steps_per_s"] / m["floor"]["steps_per_s"]
    return Figure(
        value=r,
        unit="",
        baseline=0.6,
        baseline_name="target 0.6",
        ratio=r / 0.6,
        note=f"formation-wedge {m['cyclic']['steps_per_s']:.0f} steps/s against its messaging "
        f"floor {m['floor']['steps_per_s']:.0f} steps/s",
    )


def lockstep_cyclic_floor_agent_work_steps_per_s(ctx: Context) -> Figure | None:
    """Steps/s of formation-wedge's messaging floor with every agent burning AGENT_WORK_US of
    CPU a step (floor.py's stand-in for work); baseline: the bare floor. What a controller or
    maths of that cost takes from a cyclic lockstep run on this machine."""
    m = _lockstep(ctx)
    w, fl = m["floor_agent_work"], m["floor"]
    return Figure(
        value=w["steps_per_s"],
        unit="steps/s",
        baseline=fl["steps_per_s"],
        baseline_name="the bare messaging floor",
        ratio=w["steps_per_s"] / fl["steps_per_s"],
        note=f"{AGENT_WORK_US} us of CPU per agent step; the run itself reaches "
        f"{m['cyclic']['steps_per_s'] / fl['steps_per_s']:.2f} of the bare floor",
    )


def _startup(ctx: Context) -> dict[str, Any]:
    if "startup" not in ctx.cache:
        # the run and its baseline alternate, best of each (load on the 2 cores drifts)
        walls, base = [], []
        for _ in range(1 if ctx.quick else 3):
            wall, processes = runs.startup_wall(workdir(ctx))
            walls.append(wall)
            base.append(runs.baseline_startup(processes))
        ctx.cache["startup"] = {"s": min(walls), "baseline_s": min(base), "processes": processes,
                                "all_s": walls, "all_baseline_s": base}  # fmt: skip
    return ctx.cache["startup"]


def startup_s(ctx: Context) -> Figure | None:
    """Wall time of a 7-agent `testudo run --steps 1 --no-dashboard` (target <= 3 x baseline)."""
    st = _startup(ctx)
    return Figure(
        value=st["s"],
        unit="s",
        baseline=st["baseline_s"],
        baseline_name=f"{st['processes']} processes importing zenoh and numpy",
        ratio=st["s"] / st["baseline_s"],
        note=f"formation-wedge, {st['processes']} processes (launcher, hub, proxy, clock, "
        f"recorder, 7 agents); runs " + "/".join(f"{v:.1f}" for v in st["all_s"]) + " s",
    )


def startup_baseline_s(ctx: Context) -> Figure | None:
    """The processes of startup_s, started together, importing only zenoh and numpy."""
    st = _startup(ctx)
    return Figure(
        value=st["baseline_s"],
        unit="s",
        note="/".join(f"{v:.2f}" for v in st["all_baseline_s"]) + " s",
    )


def bare_chain_steps_per_s(ctx: Context) -> Figure | None:
    """Steps/s of a direct peer-to-peer Zenoh chain making the lockstep run's hops per step."""
    c = _lockstep(ctx)["bare_chain"]
    return Figure(
        value=c["steps_per_s"],
        unit="steps/s",
        note=f"{c['steps']} steps of {c['hops_per_step']} hops, one hop "
        f"{c['hop_us_p50']:.0f} us (median); before/after the run: "
        + "/".join(f"{v:.0f}" for v in c.get("both_steps_per_s", [c["steps_per_s"]])),
    )


def lockstep_ratio_to_bare_chain(ctx: Context) -> Figure | None:
    """lockstep_steps_per_s / bare_chain_steps_per_s (target >= 1/5, aiming for 1/3)."""
    m = _lockstep(ctx)
    chain = m["bare_chain"]["steps_per_s"]
    r = m["per_agent"]["steps_per_s"] / chain
    also = "" if m["packed"] is None else f"; packed: 1 in {chain / m['packed']['steps_per_s']:.0f}"
    return Figure(
        value=r,
        unit="",
        baseline=0.2,
        baseline_name="target 1/5",
        ratio=r / 0.2,
        note=f"1 in {1 / r:.0f}{also}; aim 1/3",
    )


def _scale(ctx: Context, key: str) -> Figure:
    followers, steps = _sizes(ctx)[key]
    cache = ctx.cache.setdefault("scale", {})
    if followers not in cache:
        cache[followers] = dataclasses.asdict(runs.fleet_run(followers, workdir(ctx), steps=steps))
    t = cache[followers]
    base = _lockstep(ctx)["per_agent"]["steps_per_s"]
    stand_in = f"quick: N = {followers} stands in; " if ctx.quick else ""
    return Figure(
        value=t["steps_per_s"],
        unit="steps/s",
        baseline=base,
        baseline_name="7-agent lockstep",
        ratio=t["steps_per_s"] / base,
        note=f"{stand_in}N = {followers} followers in {t['processes']} agent processes, "
        f"{t['steps']} steps, start-up {t['startup_s']:.1f} s, peak memory "
        f"{t['peak_rss_mib']:.0f} MiB (sum of RSS)",
    )


def n100_steps_per_s(ctx: Context) -> Figure | None:
    """Steps/s with N = 100 followers end to end (target >= 20), peak memory in the note."""
    return _scale(ctx, "n100")


def n1000_steps_per_s(ctx: Context) -> Figure | None:
    """Steps/s with N = 1000 followers end to end (target >= 1), peak memory in the note."""
    return _scale(ctx, "n1000")


def n1000_peak_mib(ctx: Context) -> Figure | None:
    """Peak memory of the N = 1000 run, summed RSS of every process (target <= 2 GiB)."""
    f = _scale(ctx, "n1000")
    followers, _ = _sizes(ctx)["n1000"]
    t = ctx.cache["scale"][followers]
    return Figure(
        value=t["peak_rss_mib"],
        unit="MiB",
        baseline=2048.0,
        baseline_name="target 2 GiB",
        ratio=t["peak_rss_mib"] / 2048.0,
        note=f"{f.note.split(',')[0]}; sampled every 0.1 s",
    )


def n1000_recorder_lost(ctx: Context) -> Figure | None:
    """Per-agent messages of the N = 1000 run missing from its run.mcap (target 0): the
    recorder keeps up with the batches it splits."""
    _scale(ctx, "n1000")
    followers, _ = _sizes(ctx)["n1000"]
    t = ctx.cache["scale"][followers]
    got, want = t.get("recorded", {}), t.get("expected", {})
    lost = sum(max(0, want[k] - got.get(k, 0)) for k in want)
    return Figure(
        value=float(lost),
        unit="msgs",
        note=", ".join(f"{k} {got.get(k, 0)} of {want[k]}" for k in want) or "not counted",
    )


def n1000_maths_floor_steps_per_s(ctx: Context) -> Figure | None:
    """The most N = 1000 can do here on the maths alone: the fleet's per-agent loop in one
    process (no messaging), times the cores; baseline: the end-to-end rate."""
    followers, _ = _sizes(ctx)["n1000"]
    if "maths" not in ctx.cache:
        ctx.cache["maths"] = runs.maths_rate(followers, workdir(ctx))
    one_core, cores = ctx.cache["maths"], os.cpu_count() or 1
    end_to_end = _scale(ctx, "n1000").value
    return Figure(
        value=one_core * cores,
        unit="steps/s",
        baseline=end_to_end,
        baseline_name=f"N = {followers} end to end",
        ratio=one_core * cores / end_to_end,
        note=f"{one_core:.2f} steps/s on one core x {cores} cores, "
        f"{1e6 / (one_core * (followers + 1)):.0f} us per agent and step",
    )


def _recorder(ctx: Context) -> dict[str, Any]:
    if "recorder" not in ctx.cache:
        sc = write_fleet(1, workdir(ctx) / "fleet-1.toml")
        count = _sizes(ctx)["recorder_count"]
        ctx.cache["recorder"] = wire.recorder_throughput(count, sc, workdir(ctx))
    return ctx.cache["recorder"]


def recorder_msgs_per_s(ctx: Context) -> Figure | None:
    """Messages/s the MCAP recorder keeps up with (target >= 50,000) against a bare subscriber."""
    r = _recorder(ctx)
    return Figure(
        value=r["recorder_msgs_per_s"],
        unit="msg/s",
        baseline=r["bare_msgs_per_s"],
        baseline_name="bare subscriber, same router",
        ratio=r["recorder_msgs_per_s"] / r["bare_msgs_per_s"],
        note=f"receipt rate of {r['count']} messages; into the finalised file "
        f"{r['sustained_msgs_per_s']:.0f} msg/s (the writer thread drains after receipt)",
    )


def recorder_lost(ctx: Context) -> Figure | None:
    """Messages published but not in the recording at that rate (target 0)."""
    r = _recorder(ctx)
    return Figure(
        value=float(r["lost"]),
        unit="msgs",
        note=f"{r['recorded']} of {r['count']} in the file; bare subscriber got "
        f"{r['bare_received']}",
    )


def _proxy(ctx: Context) -> dict[str, Any]:
    if "proxy" not in ctx.cache:
        sc = write_fleet(1, workdir(ctx) / "fleet-1.toml")
        ctx.cache["proxy"] = wire.proxy_latency(_sizes(ctx)["proxy_samples"], sc)
    return ctx.cache["proxy"]


def _latency(ctx: Context, q: str) -> Figure:
    p = _proxy(ctx)
    return Figure(
        value=p[f"added_us_{q}"],
        unit="us",
        baseline=p[f"direct_rtt_us_{q}"] / 2,
        baseline_name="one hop via the router (half an echo round trip)",
        ratio=p[f"added_us_{q}"] / (p[f"direct_rtt_us_{q}"] / 2),
        note=f"{p['samples']} round trips: via proxy {p[f'proxy_rtt_us_{q}']:.0f} us, via a "
        f"bare echo {p[f'direct_rtt_us_{q}']:.0f} us; per hop = half the difference",
    )


def proxy_added_latency_us_p50(ctx: Context) -> Figure | None:
    """Median per-hop latency through the attack proxy minus a direct publication's."""
    return _latency(ctx, "p50")


def proxy_added_latency_us_p99(ctx: Context) -> Figure | None:
    """99th percentile of the same."""
    return _latency(ctx, "p99")
