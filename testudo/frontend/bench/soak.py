"""A long run's costs: every role's memory over the run, the summary's and the analysis's.

One `testudo run formation-wedge --steps N --no-dashboard --quiet` (N = 100,000; 10,000 with
`--quick`) in a child process, its process tree sampled every SAMPLE_S: each role's RSS (the
launcher, hub, proxy, clock, recorder, every agent process, found by their argv). The step
each sample was taken at comes from the record afterwards (the recorder's receipt stamp of
each proxy/step record, testudo.analysis.mcap_scan.log_times). Then, on the same record:

- soak_rss_kib_per_kstep[_ROLE]: each role's RSS growth between step N/5 and step N - N/50, per
  1,000 steps (the worst role, and each role's own key; agents: the worst agent process);
- summary_peak_mib: the launcher's own peak RSS over the run, its end-of-run summary
  included, beside its RSS at step N/5;
- analyze_N_s and analyze_N_peak_mib: `testudo.analyze` of the record in a fresh process
  (wall time, peak RSS), beside the time the mcap library alone takes to iterate the same
  file's messages (also a fresh process) and beside the arrays' own size. The two alternate
  REPEATS times and each keeps its fastest; the note gives their CPU seconds too (the
  process's own, imports left out), the figure that a shared machine's load moves least.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from pathlib import Path

import psutil

from testudo.analysis.mcap_scan import log_times
from testudo.frontend.bench.figure import Context, Figure
from testudo.frontend.bench.runtime import workdir
from testudo.logformat import names
from testudo.logformat.mcap_log import segment_files
from testudo.logformat.tally import file_metadata
from testudo.model.scenario import shipped_dir

SAMPLE_S = 0.5
STEPS, QUICK_STEPS = 100_000, 10_000
TIMEOUT_S = 3600.0
REPEATS = 2  # analyze and mcap's iteration, alternated
END_MARGIN = 50  # the growth is taken up to step N - N/END_MARGIN, while every role runs
_ROLES = ("router", "proxy", "clock", "record", "agent")
_ANALYZE = """
import json, resource, sys, time, dataclasses
import numpy as np
from testudo.api.analyze import analyze

def peak():  # VmHWM: ru_maxrss keeps the forking parent's peak across exec
    try:
        with open("/proc/self/status") as f:
            return next(int(l.split()[1]) for l in f if l.startswith("VmHWM:")) * 1024
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

imported = peak()
t, cpu = time.perf_counter(), time.process_time()
a = analyze(sys.argv[1])
dt, cpu = time.perf_counter() - t, time.process_time() - cpu
run = a.run
size = sum(getattr(run, f.name).nbytes for f in dataclasses.fields(run)
           if isinstance(getattr(run, f.name), np.ndarray))
print(json.dumps([dt, peak(), size, imported, cpu]))
"""
_ITERATE = """
import sys, time
from mcap.reader import make_reader
t, cpu = time.perf_counter(), time.process_time()
for path in sys.argv[1:]:
    with open(path, "rb") as f:
        n = sum(1 for _ in make_reader(f).iter_messages(log_time_order=False))
print(time.perf_counter() - t, time.process_time() - cpu)
"""


def _role(p: psutil.Process) -> str | None:
    """The role of a process of the run by its argv (`-m testudo ROLE ...`), agents by ids."""
    with contextlib.suppress(psutil.Error):
        argv = p.cmdline()
        if "testudo" in argv:
            i = argv.index("testudo")
            if i + 1 < len(argv) and argv[i + 1] in _ROLES:
                role = argv[i + 1]
                if role == "agent" and "--ids" in argv:
                    return f"agent {argv[argv.index('--ids') + 1]}"
                return role
    return None


def soak(ctx: Context) -> dict:
    """The soak run and the measurements on its record (cached: one run per bench)."""
    if "soak" in ctx.cache:
        return ctx.cache["soak"]
    steps = QUICK_STEPS if ctx.quick else STEPS
    out = workdir(ctx) / f"soak-{steps}"
    wedge = shipped_dir() / "formation-wedge.toml"
    argv = [sys.executable, "-P", "-m", "testudo", "run", str(wedge),
            "--steps", str(steps), "--out", str(out), "--no-dashboard", "--quiet"]  # fmt: skip
    samples: list[tuple[int, dict[str, int]]] = []  # (time ns, role -> RSS)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(out / "launcher.log", "wb") as f:
        proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT)
    top = psutil.Process(proc.pid)
    try:
        while proc.poll() is None:
            rss: dict[str, int] = {}
            with contextlib.suppress(psutil.Error):
                rss["launcher"] = top.memory_info().rss
                for p in top.children(recursive=True):
                    role = _role(p)
                    if role is not None:
                        with contextlib.suppress(psutil.Error):
                            rss[role] = p.memory_info().rss
            samples.append((time.time_ns(), rss))
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=SAMPLE_S)
            if time.perf_counter() - t0 > TIMEOUT_S:
                raise RuntimeError(f"the soak run did not end in {TIMEOUT_S:g} s")
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=60)
    if proc.returncode != 0:
        raise RuntimeError(f"the soak run exited {proc.returncode}")
    files = segment_files(out)
    stamps = log_times(out, names.proxy_step(_run_id(files)))
    result = {"steps": steps, "files": [str(f) for f in files],
              "mib": sum(f.stat().st_size for f in files) / 2**20,
              "growth": _growth(samples, stamps, steps),
              "launcher_peak": max(s[1].get("launcher", 0) for s in samples),
              "launcher_early": _at(samples, stamps, steps // 5).get("launcher", 0),
              "wall_s": time.perf_counter() - t0}  # fmt: skip
    result.update(_analyze(files))
    ctx.cache["soak"] = result
    return result


def _run_id(files: list[Path]) -> str:
    meta = file_metadata(files[0]) or {}
    return json.loads(meta.get("run", {}).get("run_id", "null")) or "?"


def _at(samples: list, stamps: list[int], step: int) -> dict[str, int]:
    """The sample taken when step `step`'s record came in (the first one after it)."""
    t = sorted(stamps)[min(step, len(stamps) - 1)]
    for when, rss in samples:
        if when >= t:
            return rss
    return samples[-1][1]


def _growth(samples: list, stamps: list[int], steps: int) -> dict[str, float]:
    """Each role's RSS growth, KiB per 1,000 steps, between step N/5 and step N - N/50: at the
    last step the roles are already exiting, and a sample then misses some of them."""
    end = steps - steps // END_MARGIN
    a, b = _at(samples, stamps, steps // 5), _at(samples, stamps, end)
    k = (end - steps // 5) / 1000
    return {role: (b[role] - a[role]) / 1024 / k for role in a if role in b}


def _analyze(files: list[Path]) -> dict:
    """testudo.analyze and mcap's iteration of the record, alternated REPEATS times."""
    an = [sys.executable, "-P", "-c", _ANALYZE, str(files[0].parent)]
    it = [sys.executable, "-P", "-c", _ITERATE, *map(str, files)]
    got: list[list[float]] = []
    base: list[list[float]] = []
    for _ in range(REPEATS):
        done = subprocess.run(an, capture_output=True, text=True, timeout=TIMEOUT_S)
        if done.returncode != 0:
            raise RuntimeError(f"analyze of the soak record failed: {done.stderr[-800:]}")
        got.append(json.loads(done.stdout.splitlines()[-1]))
        done = subprocess.run(it, capture_output=True, text=True, timeout=TIMEOUT_S)
        if done.returncode != 0:
            raise RuntimeError(f"mcap's iteration of the soak record failed: {done.stderr[-800:]}")
        base.append([float(v) for v in done.stdout.split()[-2:]])
    return {"analyze_s": min(g[0] for g in got), "analyze_peak": max(g[1] for g in got),
            "arrays": got[0][2], "imported": got[0][3], "analyze_cpu_s": min(g[4] for g in got),
            "iterate_s": min(b[0] for b in base), "iterate_cpu_s": min(b[1] for b in base),
            "repeats": REPEATS}  # fmt: skip


def analyze_s(ctx: Context) -> Figure:
    """testudo.analyze's wall time on the soak record (s), against mcap's own iteration."""
    s = soak(ctx)
    cpu, base = s["analyze_cpu_s"], s["iterate_cpu_s"]
    return Figure(s["analyze_s"], "s", s["iterate_s"], "mcap's own iteration of the file",
                  s["analyze_s"] / s["iterate_s"],
                  f"testudo.analyze of a {s['steps']}-step formation-wedge record "
                  f"({s['mib']:.0f} MiB), the fastest of {s['repeats']} alternated with "
                  f"mcap's; CPU {cpu:.1f} s against {base:.1f} s ({cpu / base:.2f}x); "
                  "target <= 3x")  # fmt: skip


def analyze_peak_mib(ctx: Context) -> Figure:
    """The analysing process's peak RSS (MiB), against the size of the run's arrays."""
    s = soak(ctx)
    peak, arrays = s["analyze_peak"] / 2**20, s["arrays"] / 2**20
    imported = s["imported"] / 2**20
    return Figure(peak, "MiB", arrays, "the run's arrays", peak / arrays,
                  f"peak RSS of the analysing process, its imports ({imported:.0f} MiB) "
                  "included; target <= 4x")  # fmt: skip


def summary_peak_mib(ctx: Context) -> Figure:
    """The launcher's peak RSS over the soak run (MiB), against its RSS at step N/5."""
    s = soak(ctx)
    peak, early = s["launcher_peak"] / 2**20, s["launcher_early"] / 2**20
    return Figure(
        peak,
        "MiB",
        early,
        f"the launcher at step {s['steps'] // 5}",
        peak / early,
        "the launcher's peak RSS, end-of-run summary included; target < 200 MiB",
    )


def soak_rss_kib_per_kstep(ctx: Context) -> Figure:
    """The worst role's RSS growth from step N/5 to N - N/50 (KiB per 1,000 steps); the note gives
    every role's."""
    g = soak(ctx)["growth"]
    worst = max(g, key=g.get)
    note = ", ".join(f"{r} {v:.1f}" for r, v in sorted(g.items()))
    return Figure(g[worst], "KiB/kstep", note=f"worst: {worst}; {note}; target < 16")


def _role_growth(role: str):
    def figure(ctx: Context) -> Figure | None:
        g = soak(ctx)["growth"]
        mine = [v for r, v in g.items() if r == role or r.startswith(f"{role} ")]
        if not mine:
            return None
        return Figure(max(mine), "KiB/kstep", note=f"RSS growth of {role} (worst process)")

    return figure


ROLE_FIGURES = {f"soak_rss_kib_per_kstep_{r}": _role_growth(r)
                for r in ("launcher", "router", "proxy", "clock", "record", "agent")}  # fmt: skip
