"""The real-time path's figures: the testbed's own latency, and the shortest periods it holds.

Every figure comes from `testudo run --realtime` records and their stamps (testudo.analysis.hops:
a packet's trip less the attack's hold). Beside them, a bare Zenoh one-way trip measured in
the same bench run (the bare chain's hop, half its round trip): the transport's own share.

- realtime_testbed_latency_ms_p50 / _p99: formation-wedge, no attack, the default packing, at
  a 10 ms period over LONG_STEPS steps;
- realtime_min_period_packed_ms: the shortest of PACKED_MS with under 1 % late on every link,
  all agents in one process;
- realtime_latency_attack_error_ms: `[[attack.latency]] ms = 5` on receiver 3 at 10 ms: that
  receiver's p50 latency less 5 ms;
- realtime_n100_min_period_ms: the shortest of N100_MS for the N = 100 tree
  (testudo/frontend/bench/fleet.py), default packing.

`testudo bench --realtime` (calibrate) is the quick calibration: formation-wedge at 50, 20,
10, 5, 2 and 1 ms, one second each, until a period fails.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from testudo.analysis.reader import read_run
from testudo.analysis.timing import timing_report
from testudo.frontend.bench import runs, wire
from testudo.frontend.bench.figure import Context, Figure
from testudo.frontend.bench.fleet import write_fleet
from testudo.frontend.bench.runtime import workdir
from testudo.model.scenario import shipped_dir

LONG_STEPS = {False: 2000, True: 100}  # the testbed latency run's steps (quick: 100)
RUN_S = {False: 3.0, True: 1.0}  # seconds of steps per period of a search
PACKED_MS = (10.0, 5.0, 2.0, 1.0)
N100_MS = {False: (100.0, 50.0, 20.0, 10.0), True: (100.0,)}
CALIBRATE_MS = (50.0, 20.0, 10.0, 5.0, 2.0, 1.0)
ON_TIME = 0.01  # a period is held when every link has under this late share
ATTACK_MS = 5.0
WEDGE_DT_MS = 100.0  # formation-wedge's and the fleet's dt


def wedge_file(workdir: Path, extra: str = "", *, name: str = "wedge-rt") -> Path:
    """formation-wedge with its attack off, and `extra` tables, as workdir/NAME.toml."""
    text = (shipped_dir() / "formation-wedge.toml").read_text()
    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / f"{name}.toml"
    path.write_text(text.replace("probability = 0.3", "probability = 0.0") + "\n" + extra)
    return path


def realtime_run(scenario: Path, out: Path, *, period_ms: float, steps: int, agents: int,
                 per_proc: int | None = None) -> dict[str, Any]:  # fmt: skip
    """One real-time run at `period_ms` (default packing unless `per_proc`): its timing."""
    per = per_proc or runs.per_process(agents)
    runs.timed_run(scenario, out, steps=steps, per_proc=per, agents=agents,
                   extra=("--realtime", "--speed", repr(WEDGE_DT_MS / period_ms)))  # fmt: skip
    return timing_report(read_run(out / "run.mcap"))


def held(t: dict[str, Any]) -> bool:
    """Under ON_TIME late on every link, and no step missed."""
    links = all(p["late_rate"] < ON_TIME for p in t["per_link"])
    return links and not any(a["missed_steps"] for a in t["per_agent"])


def shortest(scenario: Path, workdir: Path, periods: tuple[float, ...], *, agents: int,
             seconds: float, per_proc: int | None = None) -> tuple[float | None, dict]:  # fmt: skip
    """The shortest of `periods` (longest first) held, trying until one fails; with each
    tried period's late rate."""
    best, tried = None, {}
    for p in periods:
        t = realtime_run(scenario, workdir / f"rt-{scenario.stem}-{p:g}ms-{per_proc}", period_ms=p,
                         steps=max(20, round(seconds * 1e3 / p)), agents=agents,
                         per_proc=per_proc)  # fmt: skip
        tried[p] = t
        if not held(t):
            break
        best = p
    return best, tried


def _bare_ms(ctx: Context) -> float:
    if "bare_one_way" not in ctx.cache:
        ctx.cache["bare_one_way"] = wire.bare_chain(1000)["hop_us_p50"] / 1e3
    return ctx.cache["bare_one_way"]


def _testbed(ctx: Context) -> dict[str, Any]:
    if "rt_testbed" not in ctx.cache:
        work = workdir(ctx)
        ctx.cache["rt_testbed"] = realtime_run(wedge_file(work), work / "rt-testbed",
                                               period_ms=10.0, steps=LONG_STEPS[ctx.quick],
                                               agents=7)  # fmt: skip
    return ctx.cache["rt_testbed"]


def _latency(ctx: Context, key: str) -> Figure | None:
    t = _testbed(ctx)
    value, bare = t[key], _bare_ms(ctx)
    if value is None:
        return None
    return Figure(value=value, unit="ms", baseline=bare,
                  baseline_name="bare Zenoh one-way trip (half the bare chain's round trip)",
                  ratio=value / bare,
                  note=f"formation-wedge, no attack, {LONG_STEPS[ctx.quick]} steps at 10 ms, "
                  f"late rate {t['late_rate']:.3f}; target <= 0.5 ms p50, 2 ms p99")  # fmt: skip


def realtime_testbed_latency_ms_p50(ctx: Context) -> Figure | None:
    """The testbed's own p50 latency (trip less hold) at 10 ms, beside a bare one-way trip."""
    return _latency(ctx, "testbed_latency_ms_p50")


def realtime_testbed_latency_ms_p99(ctx: Context) -> Figure | None:
    """The testbed's own p99 latency at 10 ms, beside a bare one-way trip."""
    return _latency(ctx, "testbed_latency_ms_p99")


def realtime_min_period_packed_ms(ctx: Context) -> Figure | None:
    """The shortest period held with every agent of formation-wedge in one process."""
    periods = PACKED_MS[:1] if ctx.quick else PACKED_MS
    work = workdir(ctx)
    best, tried = shortest(wedge_file(work), work, periods, agents=7,
                           seconds=RUN_S[ctx.quick], per_proc=7)  # fmt: skip
    return _period_figure(ctx, best, tried, "formation-wedge, 7 agents in one process")


def realtime_n100_min_period_ms(ctx: Context) -> Figure | None:
    """The shortest period held by the N = 100 tree, default packing."""
    work = workdir(ctx)
    path = write_fleet(100, work / "fleet-100-rt.toml", steps=10)
    best, tried = shortest(path, work, N100_MS[ctx.quick], agents=101, seconds=RUN_S[ctx.quick])
    return _period_figure(ctx, best, tried, "N = 100 tree, default packing")


def _period_figure(ctx: Context, best: float | None, tried: dict, what: str) -> Figure:
    bare = _bare_ms(ctx)
    rates = ", ".join(f"{p:g} ms: {t['late_rate']:.3f}" for p, t in tried.items())
    value = max(tried) if best is None else best  # none held: the longest tried, said so
    none = "" if best is not None else f"; none held: the longest tried, {value:g} ms"
    return Figure(value=value, unit="ms", baseline=bare, baseline_name="bare Zenoh one-way trip",
                  ratio=value / bare,
                  note=f"{what}; under {100 * ON_TIME:g} % late on every link; late rates "
                  f"{rates}{none}")  # fmt: skip


def realtime_latency_attack_error_ms(ctx: Context) -> Figure | None:
    """Under a 5 ms latency attack on receiver 3 at 10 ms: its p50 latency less 5 ms."""
    work = workdir(ctx)
    path = wedge_file(work, f"[[attack.latency]]\ntargets = [3]\nms = {ATTACK_MS:g}\n",
                      name="wedge-rt-latency")  # fmt: skip
    t = realtime_run(path, work / "rt-attack", period_ms=10.0, agents=7,
                     steps=max(100, LONG_STEPS[ctx.quick] // 4))  # fmt: skip
    into = sorted(p["latency_ms_p50"] for p in t["per_link"] if p["receiver"] == 3)
    if not into or into[0] is None:
        return None
    error = into[len(into) // 2] - ATTACK_MS
    return Figure(value=error, unit="ms", baseline=ATTACK_MS, baseline_name="the attack's ms",
                  ratio=error / ATTACK_MS,
                  note=f"formation-wedge, latency {ATTACK_MS:g} ms into agent 3, 10 ms period; "
                  "target <= 0.5 ms")  # fmt: skip


def calibrate(workdir: Path) -> dict[str, Any]:
    """`testudo bench --realtime`: the shortest of CALIBRATE_MS formation-wedge holds here
    (one second each), with the testbed's latency at it."""
    best, tried = shortest(wedge_file(workdir), workdir, CALIBRATE_MS, agents=7, seconds=1.0)
    at = tried.get(best) if best is not None else None
    return {
        "shortest_period_ms": best,
        "late_rates": {f"{p:g}": t["late_rate"] for p, t in tried.items()},
        "testbed_latency_ms_p50": None if at is None else at["testbed_latency_ms_p50"],
        "testbed_latency_ms_p99": None if at is None else at["testbed_latency_ms_p99"],
    }
