"""The registry of bench figures: one function per JSON key, in the order they are printed.

A figure function takes the shared :class:`Context` and returns a :class:`Figure` (the value,
the baseline it is compared with, measured in the same bench run, and their ratio) or None
while the thing it measures is not built yet. Functions that measure two keys at once (a rate
and its baseline) store the measurement in ``ctx.cache`` so it is taken only once.
"""

from __future__ import annotations

import os
import platform
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import psutil

from testudo.frontend.bench import (
    hosts,
    monte_carlo,
    noise_floor,
    realtime,
    realtime_path,
    runtime,
    soak,
    studies,
    worst_case,
)
from testudo.frontend.bench.figure import Context, Figure

FigureFn = Callable[[Context], "Figure | None"]

# JSON key -> (section, function). Sections group the printed table.
FIGURES: dict[str, tuple[str, FigureFn]] = {
    "mc_agent_steps_per_s": ("Monte Carlo", monte_carlo.agent_steps_per_s),
    "mc_speedup_vs_loop": ("Monte Carlo", monte_carlo.speedup_vs_loop),
    "mc_1000x7x1000_s": ("Monte Carlo", monte_carlo.target_case_seconds),
    "sweep_workers_speedup": ("studies on 2 workers", studies.sweep_workers_speedup),
    "mc_workers_speedup": ("studies on 2 workers", studies.mc_workers_speedup),
    "floor_exact_s": ("noise floor", noise_floor.floor_exact_s),
    "floor_mc_s": ("noise floor", noise_floor.floor_mc_s),
    "worst_case_s": ("worst case", worst_case.worst_case_s),
    "lockstep_steps_per_s": ("lockstep", runtime.lockstep_steps_per_s),
    "bare_chain_steps_per_s": ("lockstep", runtime.bare_chain_steps_per_s),
    "lockstep_ratio_to_bare_chain": ("lockstep", runtime.lockstep_ratio_to_bare_chain),
    "lockstep_cyclic_steps_per_s": ("lockstep", runtime.lockstep_cyclic_steps_per_s),
    "lockstep_cyclic_ratio_to_bare_chain": (
        "lockstep",
        runtime.lockstep_cyclic_ratio_to_bare_chain,
    ),
    "lockstep_cyclic_floor_steps_per_s": ("lockstep", runtime.lockstep_cyclic_floor_steps_per_s),
    "lockstep_cyclic_ratio_to_floor": ("lockstep", runtime.lockstep_cyclic_ratio_to_floor),
    "lockstep_cyclic_floor_agent_work_steps_per_s": (
        "lockstep",
        runtime.lockstep_cyclic_floor_agent_work_steps_per_s,
    ),
    "startup_s": ("start-up", runtime.startup_s),
    "startup_baseline_s": ("start-up", runtime.startup_baseline_s),
    "n100_steps_per_s": ("scale", runtime.n100_steps_per_s),
    "n1000_steps_per_s": ("scale", runtime.n1000_steps_per_s),
    "n1000_peak_mib": ("scale", runtime.n1000_peak_mib),
    "n1000_recorder_lost": ("scale", runtime.n1000_recorder_lost),
    "n1000_maths_floor_steps_per_s": ("scale", runtime.n1000_maths_floor_steps_per_s),
    "recorder_msgs_per_s": ("recorder and proxy", runtime.recorder_msgs_per_s),
    "recorder_lost": ("recorder and proxy", runtime.recorder_lost),
    "proxy_added_latency_us_p50": ("recorder and proxy", runtime.proxy_added_latency_us_p50),
    "proxy_added_latency_us_p99": ("recorder and proxy", runtime.proxy_added_latency_us_p99),
    "realtime_late_rate": ("real time", realtime.realtime_late_rate),
    "realtime_late_rate_10ms": ("real time", realtime.realtime_late_rate_10ms),
    "realtime_late_rate_5ms": ("real time", realtime.realtime_late_rate_5ms),
    "realtime_late_rate_2ms": ("real time", realtime.realtime_late_rate_2ms),
    "realtime_latency_p99_ms": ("real time", realtime.realtime_latency_p99_ms),
    "realtime_min_period_ms": ("real time", realtime.realtime_min_period_ms),
    "realtime_testbed_latency_ms_p50": ("real time", realtime_path.realtime_testbed_latency_ms_p50),
    "realtime_testbed_latency_ms_p99": ("real time", realtime_path.realtime_testbed_latency_ms_p99),
    "realtime_min_period_packed_ms": ("real time", realtime_path.realtime_min_period_packed_ms),
    "realtime_latency_attack_error_ms": (
        "real time",
        realtime_path.realtime_latency_attack_error_ms,
    ),
    "realtime_n100_min_period_ms": ("real time", realtime_path.realtime_n100_min_period_ms),
    "hosts_lockstep_steps_per_s": ("hosts", hosts.hosts_lockstep_steps_per_s),
    "hosts_realtime_latency_ms_p99": ("hosts", hosts.hosts_realtime_latency_ms_p99),
    "analyze_100k_s": ("long run", soak.analyze_s),
    "analyze_100k_peak_mib": ("long run", soak.analyze_peak_mib),
    "summary_peak_mib": ("long run", soak.summary_peak_mib),
    "soak_rss_kib_per_kstep": ("long run", soak.soak_rss_kib_per_kstep),
    **{key: ("long run", fn) for key, fn in soak.ROLE_FIGURES.items()},
}


def run_all(
    ctx: Context, on_figure: Callable[[str], None] | None = None
) -> dict[str, Figure | None]:
    """Every figure of the bench, in FIGURES' order (None where a figure cannot be measured).

    Args:
        ctx: the bench's context.
        on_figure: called with each figure's key before it is measured (progress).
    """
    out: dict[str, Figure | None] = {}
    for key, (_section, fn) in FIGURES.items():
        if on_figure is not None:
            on_figure(key)
        out[key] = fn(ctx)
    return out


def machine() -> dict[str, Any]:
    """The machine the bench ran on (load matters: the 2 cores are shared)."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory_gib": round(psutil.virtual_memory().total / 2**30, 1),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "system": f"{platform.system()} {platform.release()}",
    }
