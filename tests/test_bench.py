"""`testudo bench --quick --json`: it runs, has every key of its report, and its figures are
consistent with each other (no speed thresholds: those belong to the bench, not the tests)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from testudo.frontend.bench import FIGURES, Context, Figure, realtime_path, run_all
from testudo.frontend.cli import main
from testudo.model.errors import ScenarioError

KEYS = (
    "mc_speedup_vs_loop",
    "mc_agent_steps_per_s",
    "lockstep_steps_per_s",
    "bare_chain_steps_per_s",
    "lockstep_ratio_to_bare_chain",
    "lockstep_cyclic_steps_per_s",
    "lockstep_cyclic_ratio_to_bare_chain",
    "lockstep_cyclic_floor_steps_per_s",
    "lockstep_cyclic_floor_agent_work_steps_per_s",
    "startup_s",
    "startup_baseline_s",
    "n100_steps_per_s",
    "n1000_steps_per_s",
    "n1000_maths_floor_steps_per_s",
    "recorder_msgs_per_s",
    "recorder_lost",
    "proxy_added_latency_us_p50",
    "proxy_added_latency_us_p99",
    "realtime_late_rate",
    "realtime_late_rate_10ms",
    "realtime_late_rate_5ms",
    "realtime_late_rate_2ms",
    "realtime_latency_p99_ms",
    "realtime_min_period_ms",
    "realtime_testbed_latency_ms_p50",
    "realtime_testbed_latency_ms_p99",
    "realtime_min_period_packed_ms",
    "realtime_latency_attack_error_ms",
    "realtime_n100_min_period_ms",
    "hosts_lockstep_steps_per_s",
    "hosts_realtime_latency_ms_p99",
    "analyze_100k_s",
    "analyze_100k_peak_mib",
    "summary_peak_mib",
    "soak_rss_kib_per_kstep",
    "soak_rss_kib_per_kstep_launcher",
    "soak_rss_kib_per_kstep_router",
    "soak_rss_kib_per_kstep_proxy",
    "soak_rss_kib_per_kstep_clock",
    "soak_rss_kib_per_kstep_record",
    "soak_rss_kib_per_kstep_agent",
)
SOAK = {  # a canned soak measurement (testudo/frontend/bench/soak.py): the arithmetic only
    "steps": 10_000, "files": [], "mib": 19.0, "wall_s": 40.0,
    "growth": {"launcher": 1.0, "router": 3.0, "proxy": 2.0, "clock": 0.5, "record": 12.0,
               "agent 0": 4.0, "agent 1..3": 6.0},
    "launcher_peak": 80 * 2**20, "launcher_early": 64 * 2**20,
    "analyze_s": 6.0, "iterate_s": 3.0, "analyze_peak": 300 * 2**20, "arrays": 100 * 2**20,
    "imported": 120 * 2**20, "analyze_cpu_s": 5.0, "iterate_cpu_s": 2.5, "repeats": 2,
}  # fmt: skip


@pytest.mark.process
def test_bench_quick_json(capsys):
    assert main(["bench", "--quick", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    for key in KEYS:
        assert key in res and key in res["figures"]
    assert res["quick"] is True
    assert res["machine"]["cores"] >= 1 and res["machine"]["memory_gib"] > 0
    rate = res["figures"]["mc_agent_steps_per_s"]
    assert rate["value"] == res["mc_agent_steps_per_s"] > 0 and rate["baseline"] > 0
    assert rate["ratio"] == pytest.approx(rate["value"] / rate["baseline"], rel=1e-12)
    assert res["mc_speedup_vs_loop"] == pytest.approx(rate["ratio"], rel=1e-12)
    # The rates are the measured work over the measured wall time.
    mc = res["monte_carlo"]
    b = mc["batched"]
    work = b["runs"] * b["steps"] * mc["agents"]
    assert res["mc_agent_steps_per_s"] == pytest.approx(work / b["wall_s"], rel=1e-12)
    # Figures not built yet are null, never a made-up number.
    for key in KEYS:
        fig = res["figures"][key]
        assert (fig is None) == (res[key] is None)


def test_the_long_run_figures_from_a_soak(scenario_dir):
    """analyze_100k_*, summary_peak_mib and soak_rss_kib_per_kstep[_ROLE] from one soak."""
    ctx = Context(quick=True, scenario=scenario_dir / "paper-example-1-designed.toml")
    ctx.cache["soak"] = SOAK
    figs = {key: fn(ctx) for key, (section, fn) in FIGURES.items() if section == "long run"}
    assert set(figs) == {k for k in KEYS if k.startswith(("analyze_", "summary_", "soak_"))}
    assert (figs["analyze_100k_s"].value, figs["analyze_100k_s"].ratio) == (6.0, 2.0)
    assert "CPU 5.0 s against 2.5 s (2.00x)" in figs["analyze_100k_s"].note
    peak = figs["analyze_100k_peak_mib"]
    assert (peak.value, peak.baseline, peak.ratio) == (300.0, 100.0, 3.0)
    assert "120 MiB" in peak.note
    assert figs["summary_peak_mib"].value == 80.0 and figs["summary_peak_mib"].ratio == 1.25
    assert figs["soak_rss_kib_per_kstep"].value == 12.0
    assert "worst: record" in figs["soak_rss_kib_per_kstep"].note
    assert figs["soak_rss_kib_per_kstep_agent"].value == 6.0  # the worst agent process
    assert figs["soak_rss_kib_per_kstep_record"].value == 12.0


@pytest.mark.process
def test_registry_functions_return_figures_or_none(scenario_dir):
    ctx = Context(quick=True, scenario=scenario_dir / "paper-example-1-designed.toml")
    ctx.cache["soak"] = SOAK
    ctx.cache["mc"] = {  # a canned measurement: the figure arithmetic, not the timing
        "scenario": "s",
        "agents": 7,
        "loop": {"runs": 1, "steps": 10, "wall_s": 1.0, "cpu_s": 1.0},
        "batched": {"runs": 1000, "steps": 1000, "wall_s": 5.0, "cpu_s": 4.0},
        "loop_rate": 70.0,
        "batched_rate": 7e6 / 5.0,
        "loop_rate_cpu": 70.0,
        "batched_rate_cpu": 7e6 / 4.0,
    }
    figs = run_all(ctx)
    assert list(figs) == list(FIGURES)
    assert all(f is None or isinstance(f, Figure) for f in figs.values())
    assert figs["mc_speedup_vs_loop"].value == pytest.approx(2e4)
    t = figs["mc_1000x7x1000_s"]
    assert t.value == 5.0 and t.baseline == pytest.approx(1e5) and "measured" in t.note


def test_bench_text_and_errors(tmp_path, capsys):
    with pytest.raises(ScenarioError, match="no such scenario file, and no shipped scenario"):
        from testudo.frontend.commands.bench import bench

        bench(scenario=tmp_path / "missing.toml")
    assert main(["bench", "--scenario", str(tmp_path / "missing.toml")]) == 2
    assert "no such scenario file" in capsys.readouterr().err


def test_a_period_is_held_when_every_link_is_on_time_and_no_step_missed():
    def timing(late: list[float], missed: int = 0) -> dict:
        return {"per_link": [{"late_rate": r} for r in late],
                "per_agent": [{"missed_steps": missed}], "late_rate": max(late)}  # fmt: skip

    assert realtime_path.held(timing([0.0, 0.009]))
    assert not realtime_path.held(timing([0.0, 0.01]))  # one link at 1 % is not held
    assert not realtime_path.held(timing([0.0, 0.0], missed=1))
    ctx = Context(quick=True, scenario=Path("s.toml"), cache={"bare_one_way": 0.05})
    fig = realtime_path._period_figure(ctx, None, {10.0: timing([0.2]), 5.0: timing([0.5])}, "x")
    assert (fig.value, fig.ratio) == (10.0, pytest.approx(200.0))
    assert fig.note.endswith("late rates 10 ms: 0.200, 5 ms: 0.500; none held: the longest "
                             "tried, 10 ms")  # fmt: skip


def test_bench_realtime_prints_the_shortest_period_held(monkeypatch, capsys):
    got = {"shortest_period_ms": 10.0, "late_rates": {"20": 0.0, "10": 0.004, "5": 0.3},
           "testbed_latency_ms_p50": 0.81, "testbed_latency_ms_p99": 2.5}  # fmt: skip
    monkeypatch.setattr(realtime_path, "calibrate", lambda _workdir: dict(got))
    assert main(["bench", "--realtime"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("testudo bench --realtime: this machine holds 10 ms (testbed latency "
                           "p50 0.81 ms, p99 2.5 ms there); formation-wedge, under 1 % late on "
                           "every link and no step missed; late rates 20 ms: 0.000, 10 ms: "
                           "0.004, 5 ms: 0.300; load ")  # fmt: skip
    assert main(["bench", "--realtime", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["shortest_period_ms"] == 10.0 and res["elapsed_s"] >= 0
