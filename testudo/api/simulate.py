"""testudo.simulate: in-process Monte Carlo of the closed loop with attacks.

It runs the batched engine (testudo.agents.batched), which equals the per-agent reference
(testudo.agents.simulate) run by run; `record=` and `engine="reference"` take the reference
path. A scenario with its own [protocol] controller (testudo.model.controller) runs on the reference
path in absolute coordinates: the batched engine and the leader frame are exact only for the
built-in protocol (9). With an unstable A it runs in the leader frame by default (exact, no
float64 horizon); in the absolute frame the steps past the precision horizon K
(testudo.agents.precision) are reported as "precision lost from step K", and the verdict looks
only at the steps before K.

With `executor=` the runs are split into tasks (testudo.api.tasks): pieces of the runs, each
run drawing its own streams (agents/noise.py: keyed by seed, run and agent), so the split gives
the serial numbers bit for bit; fast draws come one generator per engine chunk, and a task is
then one such chunk.
"""

from __future__ import annotations

import concurrent.futures as cf
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np

from testudo.agents.batched import Frame, batchable, chunk_runs, simulate_batch, users_code
from testudo.agents.measures import consensus_error, offsets_of
from testudo.agents.realtime import run_realtime
from testudo.agents.simulate import run_once
from testudo.agents.theory import spectral_radius
from testudo.analysis.reader import read_run
from testudo.analysis.timing import first_difference, is_realtime, recorded_timing
from testudo.api.results import Simulation
from testudo.api.tasks import Task, check_executor, chunks, run_tasks, study_threads
from testudo.model.errors import ArgumentError
from testudo.model.scenario import Scenario, load_scenario
from testudo.network.simulated import record_realtime, record_run

Progress = Callable[[int, int], None]  # (agent-steps done, total)


def as_scenario(scenario: Scenario | str | Path, *, realtime: bool = False) -> Scenario:
    """A Scenario as given, or the file (or shipped scenario's name) loaded (`realtime`: in
    real-time mode, see load_scenario)."""
    if isinstance(scenario, Scenario):
        return scenario
    return load_scenario(scenario, realtime=realtime)


def resolve_frame(sc: Scenario, frame: str, *, absolute: bool = False) -> Frame:
    """frame="auto": the leader frame when rho(A) > 1 (unless `absolute` is forced)."""
    if frame != "auto":
        return frame  # type: ignore[return-value]
    if absolute:
        return "absolute"
    return "leader" if spectral_radius(np.array(sc.dynamics.A)) > 1 else "absolute"


def _users_name(sc: Scenario) -> str:
    spec = sc.controller if sc.controller is not None else sc.attack.plugin[0].spec
    return spec.name


def controller_note(sc: Scenario, engine: str, frame: str) -> str:
    """The one line a driver prints when the scenario's own controller (or a plug-in
    attacker: testudo.agents.batched.users_code) makes it fall back."""
    asked = [f"--engine {engine}" if engine == "batched" else "",
             f"--frame {frame}" if frame == "leader" else ""]  # fmt: skip
    over = " (instead of " + " and ".join(a for a in asked if a) + ")" if any(asked) else ""
    spec = sc.controller
    if spec is None:
        plugin = sc.attack.plugin[0]
        return (
            f"testudo: attacker {plugin.spec.name} ({plugin.spec.ref}): per-agent reference "
            f"loop, absolute frame{over}; the batched engine runs only the built-in attack "
            "models and plug-ins with decide_batch, the leader frame only the built-in ones"
        )
    return (
        f"testudo: controller {spec.name} ({spec.ref}): per-agent reference loop, absolute "
        f"frame{over}; the batched engine and the leader frame run only the built-in (9)"
    )


def monte_carlo(
    sc: Scenario,
    runs: int,
    *,
    engine: Literal["batched", "reference"] = "batched",
    fast_draws: bool = False,
    on_progress: Progress | None = None,
    record: Path | None = None,
    frame: Frame = "absolute",
) -> tuple[np.ndarray, np.ndarray]:
    """[run, step] mean-square consensus errors and [run] attacked shares of `runs` runs."""
    tick = on_progress or (lambda _done, _total: None)
    total = runs * sc.run.steps * len(sc.agents)
    with np.errstate(over="ignore", invalid="ignore"):
        if engine == "batched":
            draws = "fast" if fast_draws else "reference"
            res = simulate_batch(sc, runs, draws=draws, on_progress=tick, frame=frame)
            return res.ms, res.attack_share
        offsets = offsets_of(sc)
        ms, share = np.empty((runs, sc.run.steps)), np.empty(runs)
        for r in range(runs):
            tr = record_run(sc, record) if record is not None else run_once(sc, run=r, frame=frame)
            ms[r] = consensus_error(tr.z, offsets)
            share[r] = float(tr.attacked[:, 1:].mean())
            tick((r + 1) * sc.run.steps * len(sc.agents), total)
        return ms, share


# A task holds between 2 and 256 runs, about an eighth of them (the numbers do not depend on it).
TASK_RUNS = (2, 256, 8)


def run_pieces(sc: Scenario, runs: int, *, fast_draws: bool = False) -> list[tuple[int, int]]:
    """The [lo, hi) runs of each Monte Carlo task.

    Pieces of about runs / 8 (TASK_RUNS), none wider than the engine's own chunk
    (agents/batched.chunk_runs) and none of one run, except the run the serial study itself
    simulates alone (a last chunk of one run: see chunk_runs). Equal pieces over all the runs,
    not pieces of each chunk: a batch's time per step is mostly fixed, so a few wide tasks cost
    what the serial chunks cost, where a narrow remainder of every chunk adds a step loop each.
    With fast draws the pieces are the chunks themselves (their generator is keyed by the chunk).
    """
    big = chunk_runs(sc)
    if fast_draws or big == 1:
        return [(lo, min(runs, lo + big)) for lo in range(0, runs, big)]
    lo_n, hi_n, parts = TASK_RUNS
    size = min(big, max(lo_n, min(hi_n, math.ceil(runs / parts))))
    alone = runs > big and runs % big == 1  # the serial study's last chunk: one run
    out = chunks(runs - alone, size)
    return [*out, (runs - 1, runs)] if alone else out


def mc_chunk(
    sc: Scenario, lo: int, hi: int, engine: str, draws: str, frame: Frame
) -> tuple[np.ndarray, np.ndarray]:
    """One Monte Carlo task: [run, step] errors and [run] attacked shares of runs lo..hi-1."""
    with np.errstate(over="ignore", invalid="ignore"):
        if engine == "batched":
            res = simulate_batch(sc, hi - lo, first_run=lo, draws=draws, frame=frame)  # type: ignore[arg-type]
            return res.ms, res.attack_share
        offsets = offsets_of(sc)
        trs = [run_once(sc, run=r, frame=frame) for r in range(lo, hi)]
        ms = np.array([consensus_error(tr.z, offsets) for tr in trs])
        return ms, np.array([float(tr.attacked[:, 1:].mean()) for tr in trs])


def split_monte_carlo(
    sc: Scenario,
    runs: int,
    executor: cf.Executor,
    *,
    engine: Literal["batched", "reference"],
    fast_draws: bool,
    on_progress: Progress | None,
    frame: Frame,
) -> tuple[np.ndarray, np.ndarray]:
    """monte_carlo's numbers, its runs split into tasks on `executor` (run_pieces)."""
    pieces = run_pieces(sc, runs, fast_draws=fast_draws and engine == "batched")
    draws = "fast" if fast_draws else "reference"
    tasks = [Task(f"runs {lo}..{hi - 1}", mc_chunk, (sc, lo, hi, engine, draws, frame))
             for lo, hi in pieces]  # fmt: skip
    per_run, done = sc.run.steps * len(sc.agents), [0]

    def finished(i: int) -> None:
        done[0] += pieces[i][1] - pieces[i][0]
        if on_progress is not None:
            on_progress(done[0] * per_run, runs * per_run)

    parts = run_tasks(tasks, executor, on_done=finished, what="simulate")
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _choose(
    sc: Scenario, *, runs: int, record: Path | None, engine: str, fast_draws: bool, frame: str
) -> tuple[Literal["batched", "reference"], Frame]:
    """The engine and frame that "auto" means for this scenario, or an ArgumentError."""
    if runs < 1:
        raise ArgumentError(f"runs: must be at least 1, got {runs}")
    if record is not None and runs != 1:
        raise ArgumentError("record: needs runs=1 (one recorded run)")
    if record is not None and engine == "batched":
        raise ArgumentError("record: records the reference path; drop engine='batched'")
    if fast_draws and engine == "reference":
        raise ArgumentError("fast_draws: only the batched engine has fast draws")
    if record is not None and frame == "leader":
        raise ArgumentError("record: records the runtime's absolute coordinates; drop frame")
    if engine == "batched" and not batchable(sc):
        raise ArgumentError(
            "engine='batched': has no deception attacks nor detector; use engine='reference'"
        )
    own = users_code(sc)  # a user's controller or attacker: the per-agent loop
    own = own or (frame == "leader" and bool(sc.attack.plugin))  # the batched: absolute only
    if fast_draws and own:
        raise ArgumentError(f"fast_draws: the batched engine cannot run {_users_name(sc)}")
    if frame == "leader" and not batchable(sc):
        # a replayed or scaled estimate is not the same shift of the leader's state
        raise ArgumentError("frame='leader': not with deception attacks or the detector")
    per_agent = record is not None or engine == "reference" or not batchable(sc) or own
    absolute = record is not None or not batchable(sc) or own or bool(sc.attack.plugin)
    return ("reference" if per_agent else "batched"), resolve_frame(sc, frame, absolute=absolute)


def simulate(
    scenario: Scenario | str | Path,
    *,
    runs: int = 1,
    steps: int | None = None,
    seed: int | None = None,
    engine: Literal["auto", "batched", "reference"] = "auto",
    frame: Literal["auto", "absolute", "leader"] = "auto",
    fast_draws: bool = False,
    record: Path | None = None,
    on_progress: Progress | None = None,
    realtime: bool = False,
    fates: Path | None = None,
    executor: cf.Executor | None = None,
) -> Simulation:
    """In-process Monte Carlo of the whole closed loop with attacks.

    Args:
        scenario: a Scenario, a scenario file or a shipped scenario's name.
        runs: Monte Carlo runs (independent noise and attack draws, one seed).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        engine: "batched" (vectorised over runs), "reference" (the per-agent cores, filterpy)
            or "auto" (batched unless `record` or the scenario needs the per-agent loop). Both
            give the same numbers.
        frame: "absolute" (the agents' own coordinates, as `testudo run`), "leader" (relative
            to the leader's true state: exact, no float64 horizon) or "auto" (leader when
            rho(A) > 1, absolute otherwise; absolute with `record`).
        fast_draws: batched engine only: draw all noise from one generator (faster; not the
            agents' own streams, so not comparable run by run with `testudo run`).
        record: with runs=1, write the runtime's MCAP channels to this file.
        on_progress: called with (agent-steps done, total) as the runs go.
        realtime: real-time mode in virtual time (also when the file says run.mode =
            "realtime"): the latency and stall attacks drawn with the seed, deadlines and the
            late rule applied; `record` writes the fates too (docs/realtime.md).
        fates: replay the fates of this real-time record (RUN.mcap): what each follower had
            at its deadline and the steps each agent missed; gives that run's states bit for
            bit (figure `fates_replay` says so, or where they differ).
        executor: run the Monte Carlo's runs as tasks on this concurrent.futures.Executor
            (a ProcessPoolExecutor, a Dask client's get_executor(), an MPIPoolExecutor; None:
            serial). The numbers are the serial ones, bit for bit (docs/studies.md). A
            recorded or real-time run is serial.

    Returns:
        A Simulation: `ms` (runs, steps), `attack_share` (runs,), and the figures of
        `testudo simulate --json` (`to_dict()`).
    """
    check_executor(executor)
    sc = as_scenario(scenario, realtime=realtime or fates is not None)
    sc = sc.with_overrides(steps=steps, seed=seed)
    if realtime or fates is not None or sc.run.realtime:
        return _realtime(sc, runs=runs, fates=fates, record=record, engine=engine, frame=frame)
    chosen, chosen_frame = _choose(
        sc, runs=runs, record=record, engine=engine, fast_draws=fast_draws, frame=frame
    )
    if record is not None:
        try:  # as `run --out` does: the record's folder is made
            record.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ArgumentError(f"record: cannot make {record.parent}: {e.strerror}") from None
    t0 = time.perf_counter()
    with study_threads():  # one BLAS thread, as on every worker (testudo.api.tasks)
        if executor is not None and record is None:
            ms_runs, share = split_monte_carlo(sc, runs, executor, engine=chosen,
                                               fast_draws=fast_draws, on_progress=on_progress,
                                               frame=chosen_frame)  # fmt: skip
        else:
            ms_runs, share = monte_carlo(sc, runs, engine=chosen, fast_draws=fast_draws,
                                         on_progress=on_progress, record=record,
                                         frame=chosen_frame)  # fmt: skip
    elapsed = time.perf_counter() - t0
    return Simulation(scenario=sc, ms=ms_runs, attack_share=share, frame=chosen_frame,
                      engine=chosen, draws="fast" if fast_draws else "reference",
                      elapsed_s=elapsed)  # fmt: skip


def _realtime(sc: Scenario, *, runs: int, fates: Path | None, record: Path | None,
              engine: str, frame: str) -> Simulation:  # fmt: skip
    """realtime / fates: the per-agent real-time loop (testudo.agents.realtime)."""
    if runs < 1:
        raise ArgumentError(f"runs: must be at least 1, got {runs}")
    if engine == "batched" or frame == "leader":
        raise ArgumentError("realtime: runs the per-agent loop in absolute coordinates; drop "
                            "engine='batched' and frame='leader'")  # fmt: skip
    if record is not None and runs != 1:
        raise ArgumentError("record: needs runs=1 (one recorded run)")
    timing = rec = None
    if fates is not None:
        if runs != 1:
            raise ArgumentError("fates: replays one recorded run; drop runs")
        rec = read_run(fates)
        if not is_realtime(rec):
            raise ArgumentError(f"fates: {fates} is a lockstep record: it has no fates to replay")
        timing = recorded_timing(rec)
        sc = sc.with_overrides(steps=rec.steps)
    if record is not None:
        try:
            record.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ArgumentError(f"record: cannot make {record.parent}: {e.strerror}") from None
    sc = sc.as_realtime()
    offsets = offsets_of(sc)
    t0 = time.perf_counter()
    ms_runs, share = np.empty((runs, sc.run.steps)), np.empty(runs)
    with np.errstate(over="ignore", invalid="ignore"):
        for r in range(runs):
            if record is not None:
                src = "simulate --fates" if fates is not None else "simulate --realtime"
                tr = record_realtime(sc, record, timing, source=src)
            else:
                tr = run_realtime(sc, timing, run=r)
            ms_runs[r] = consensus_error(tr.z, offsets)
            share[r] = float(tr.attacked[:, 1:].mean())
    elapsed = time.perf_counter() - t0
    replay = None
    if rec is not None:
        replay = first_difference(rec, tr) or "the record's states, bit for bit"
    return Simulation(scenario=sc, ms=ms_runs, attack_share=share, frame="absolute",
                      engine="realtime", draws="fates" if fates is not None else "reference",
                      elapsed_s=elapsed, fates_replay=replay)  # fmt: skip
