"""`testudo simulate`: in-process Monte Carlo of the closed loop with attacks.

It runs the batched engine (testudo.agents.batched), which equals the per-agent reference
(testudo.agents.simulate) run by run; `--record` and `--engine reference` take the reference
path. A scenario with its own [protocol] controller (testudo.controller) runs on the reference
path in absolute coordinates: the batched engine and the leader frame are exact only for the
built-in protocol (9); simulate says so once, on stderr. With an unstable A it runs in the
leader frame by default (exact, no float64 horizon);
in the absolute frame the steps past the precision horizon K (testudo.agents.precision) are
reported as "precision lost from step K", and the verdict looks only at the steps before K.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Literal

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from testudo.agents.batched import Frame, batchable, simulate_batch
from testudo.agents.dos import effective_attack_rate
from testudo.agents.measures import consensus_error, judge, noise_floor, offsets_of, windows
from testudo.agents.precision import precision_horizon
from testudo.agents.realtime import run_realtime
from testudo.agents.simulate import run_once
from testudo.agents.theory import spectral_radius
from testudo.analysis.reader import read_run
from testudo.analysis.timing import first_difference, is_realtime, recorded_timing
from testudo.commands.arg_types import ScenarioArg
from testudo.errors import UsageError
from testudo.messages import json_text
from testudo.network.simulated import record_realtime, record_run
from testudo.scenario import Scenario, load_scenario


def monte_carlo(
    sc: Scenario,
    runs: int,
    *,
    engine: Literal["batched", "reference"] = "batched",
    fast_draws: bool = False,
    progress: bool = False,
    record: Path | None = None,
    frame: Frame = "absolute",
) -> tuple[np.ndarray, np.ndarray]:
    """[run, step] mean-square consensus errors and [run] attacked shares of `runs` runs."""
    total = runs * sc.run.steps * len(sc.agents)
    with Progress(transient=True, disable=not progress, console=Console(stderr=True)) as bar:
        task = bar.add_task("simulating", total=total)
        with np.errstate(over="ignore", invalid="ignore"):
            if engine == "batched":
                res = simulate_batch(
                    sc,
                    runs,
                    draws="fast" if fast_draws else "reference",
                    on_progress=lambda done, _t: bar.update(task, completed=done),
                    frame=frame,
                )
                return res.ms, res.attack_share

            offsets = offsets_of(sc)
            ms, share = np.empty((runs, sc.run.steps)), np.empty(runs)
            for r in range(runs):
                if record is not None:
                    tr = record_run(sc, record)
                else:
                    tr = run_once(sc, run=r, frame=frame)
                ms[r] = consensus_error(tr.z, offsets)
                share[r] = float(tr.attacked[:, 1:].mean())
                bar.advance(task, sc.run.steps * len(sc.agents))
            return ms, share


def simulate(
    scenario: ScenarioArg,
    /,
    *,
    runs: int = 1,
    steps: int | None = None,
    seed: int | None = None,
    json: bool = False,
    record: Path | None = None,
    engine: Literal["auto", "batched", "reference"] = "auto",
    fast_draws: bool = False,
    frame: Literal["auto", "absolute", "leader"] = "auto",
    realtime: bool = False,
    fates: Path | None = None,
) -> int:
    """In-process Monte Carlo of the whole closed loop with attacks.

    Args:
        scenario: the scenario TOML file.
        runs: Monte Carlo runs (independent noise and attack draws, one seed).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        json: print the results as JSON (key ms_consensus_error: one number per step).
        record: with --runs 1, write the runtime's MCAP channels to this file.
        engine: "batched" (vectorised over runs), "reference" (the per-agent cores, filterpy)
            or "auto" (batched unless --record). Both give the same numbers.
        fast_draws: batched engine only: draw all noise from one generator (faster; not the
            agents' own streams, so not comparable run by run with `testudo run`).
        frame: "absolute" (the agents' own coordinates, as `testudo run`), "leader" (relative
            to the leader's true state: exact, no float64 horizon) or "auto" (leader when
            rho(A) > 1, absolute otherwise; absolute with --record).
        realtime: real-time mode in virtual time (also when the file says run.mode =
            "realtime"): the latency and stall attacks drawn with the seed, deadlines and the
            late rule applied; --record writes the fates too (docs/realtime.md).
        fates: replay the fates of this real-time record (RUN.mcap): what each follower had
            at its deadline and the steps each agent missed; gives that run's states bit for
            bit.
    """
    if runs < 1:
        raise UsageError(f"--runs: must be at least 1, got {runs}")
    if record is not None and runs != 1:
        raise UsageError("--record: needs --runs 1 (one recorded run)")
    if record is not None and engine == "batched":
        raise UsageError("--record: records the reference path; drop --engine batched")
    if fast_draws and engine == "reference":
        raise UsageError("--fast-draws: only the batched engine has fast draws")
    if record is not None and frame == "leader":
        raise UsageError("--record: records the runtime's absolute coordinates; drop --frame")
    sc = load_scenario(scenario).with_overrides(steps=steps, seed=seed)
    if record is not None:
        try:  # as `run --out` does: the record's folder is made
            record.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UsageError(f"--record: cannot make {record.parent}: {e.strerror}") from None
    if realtime or fates is not None or sc.run.realtime:
        return _realtime(sc, runs=runs, fates=fates, record=record, json=json,
                         engine=engine, frame=frame)  # fmt: skip
    if engine == "batched" and not batchable(sc):
        raise UsageError(
            "--engine batched: has no deception attacks nor detector; use --engine reference"
        )
    own = sc.controller is not None  # a user's controller: the per-agent loop (it says so)
    if fast_draws and own:
        raise UsageError(f"--fast-draws: the batched engine cannot run {sc.controller.name}")
    per_agent = record is not None or engine == "reference" or not batchable(sc) or own
    chosen = "reference" if per_agent else "batched"
    if frame == "leader" and not batchable(sc):
        # a replayed or scaled estimate is not the same shift of the leader's state
        raise UsageError("--frame leader: not with deception attacks or the detector (absolute)")
    absolute = record is not None or not batchable(sc) or own
    chosen_frame = resolve_frame(sc, frame, absolute=absolute)
    if own:
        print(controller_note(sc, engine, frame), file=sys.stderr, flush=True)
    big = runs * sc.run.steps * len(sc.agents) > 200_000
    t0 = time.perf_counter()
    ms_runs, share = monte_carlo(
        sc,
        runs,
        engine=chosen,
        fast_draws=fast_draws,
        progress=big and not json,
        record=record,
        frame=chosen_frame,
    )
    elapsed = time.perf_counter() - t0
    result = _summary(sc, ms_runs, float(share.mean()), frame=chosen_frame)
    result.update(
        engine=chosen,
        draws="fast" if fast_draws else "reference",
        elapsed_s=elapsed,
        agent_steps_per_s=runs * sc.run.steps * len(sc.agents) / max(elapsed, 1e-9),
    )
    if json:
        print(json_text(result))
    else:
        _print_table(sc, result)
    return 0


def _realtime(sc: Scenario, *, runs: int, fates: Path | None, record: Path | None, json: bool,
              engine: str, frame: str) -> int:  # fmt: skip
    """simulate --realtime / --fates: the per-agent real-time loop (testudo.agents.realtime)."""
    if engine == "batched" or frame == "leader":
        raise UsageError("--realtime: runs the per-agent loop in absolute coordinates; drop "
                         "--engine batched and --frame leader")  # fmt: skip
    timing = rec = None
    if fates is not None:
        if runs != 1:
            raise UsageError("--fates: replays one recorded run; drop --runs")
        rec = read_run(fates)
        if not is_realtime(rec):
            raise UsageError(f"--fates: {fates} is a lockstep record: it has no fates to replay")
        timing = recorded_timing(rec)
        sc = sc.with_overrides(steps=rec.steps)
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
    result = _summary(sc, ms_runs, float(share.mean()), frame="absolute")
    result.update(engine="realtime", draws="fates" if fates is not None else "reference",
                  elapsed_s=elapsed,
                  agent_steps_per_s=runs * sc.run.steps * len(sc.agents) / max(elapsed, 1e-9),
                  mode="realtime", deadline=sc.run.deadline, late=sc.run.late)  # fmt: skip
    if rec is not None:
        result["fates_replay"] = first_difference(rec, tr) or "the record's states, bit for bit"
    if json:
        print(json_text(result))
    else:
        _print_table(sc, result)
        if rec is not None:
            print(f"replay of {fates}: {result['fates_replay']}")
    return 0


def controller_note(sc: Scenario, engine: str, frame: str) -> str:
    """The one line a driver prints when the scenario's own controller makes it fall back."""
    spec = sc.controller
    assert spec is not None
    asked = [f"--engine {engine}" if engine == "batched" else "",
             f"--frame {frame}" if frame == "leader" else ""]  # fmt: skip
    over = " (instead of " + " and ".join(a for a in asked if a) + ")" if any(asked) else ""
    return (
        f"testudo: controller {spec.name} ({spec.ref}): per-agent reference loop, absolute "
        f"frame{over}; the batched engine and the leader frame run only the built-in (9)"
    )


def resolve_frame(sc: Scenario, frame: str, *, absolute: bool = False) -> Frame:
    """--frame auto: the leader frame when rho(A) > 1 (unless `absolute` is forced)."""
    if frame != "auto":
        return frame  # type: ignore[return-value]
    if absolute:
        return "absolute"
    return "leader" if spectral_radius(np.array(sc.dynamics.A)) > 1 else "absolute"


def _summary(sc: Scenario, ms_runs: np.ndarray, attack_rate: float, *, frame: Frame) -> dict:
    runs = ms_runs.shape[0]
    verdict = judge(ms_runs.mean(axis=0), precision_horizon(sc).step, frame)
    valid = ms_runs[:, : verdict["valid_steps"]]
    with np.errstate(over="ignore", invalid="ignore"):
        ms = ms_runs.mean(axis=0)
        tail = max(1, valid.shape[1] // 4)
        floors = valid[:, -tail:].mean(axis=1)
        if runs > 1:
            se = ms_runs.std(axis=0, ddof=1) / np.sqrt(runs)
            floor_se = float(floors.std(ddof=1) / np.sqrt(runs))
    return {
        "scenario": sc.name,
        "runs": runs,
        "steps": sc.run.steps,
        "seed": sc.run.seed,
        "compensation": sc.compensation,
        "controller": None if sc.controller is None else sc.controller.ref,
        "controller_params": None if sc.controller is None else sc.controller.plain_params,
        "frame": frame,
        "ms_consensus_error": [float(v) for v in ms],
        "ms_std_error": [float(v) for v in se] if runs > 1 else None,
        "noise_floor": noise_floor(ms[: verdict["valid_steps"]]),
        "noise_floor_std_error": floor_se if runs > 1 else None,
        "final": float(ms[-1]),
        **verdict,
        "attack_rate_nominal": sc.attack.probability,
        "attack_rate_effective": effective_attack_rate(sc.attack.probability, sc.attack.max_burst),
        "attack_rate_measured": attack_rate,
    }


def _print_table(sc: Scenario, res: dict) -> None:
    ms = res["ms_consensus_error"]
    se = res["ms_std_error"]
    T = len(ms)
    table = Table(title=f"{sc.name}: mean-square consensus error over {res['runs']} run(s)")
    table.add_column("steps")
    table.add_column("E||z_i - z_0 - f_i||^2", justify="right")
    if se is not None:
        table.add_column("± std error", justify="right")
    lost = res["precision_lost_from"]
    for lo, hi in windows(T):
        mark = " (precision lost)" if lost is not None and hi > lost else ""
        row = [f"{lo}..{hi - 1}", f"{np.mean(ms[lo:hi]):.4g}{mark}"]
        if se is not None:
            row.append(f"{np.sqrt(np.mean(np.square(se[lo:hi]))):.2g}")
        table.add_row(*row)
    console = Console()
    console.print(table)
    console.print(
        f"attack rate: nominal {res['attack_rate_nominal']:.3f}, effective "
        f"{res['attack_rate_effective']:.3f}, measured {res['attack_rate_measured']:.3f}"
    )
    console.print(
        f"{res['engine']} engine, {res['frame']} frame: {res['elapsed_s']:.2f} s, "
        f"{res['agent_steps_per_s']:.3g} agent-steps/s"
    )
    K = res["precision_horizon"]
    if K is not None:
        console.print(
            f"float64 precision horizon of absolute coordinates: step {K}"
            + (" (the leader frame has none)" if res["frame"] == "leader" else "")
        )
    g = res["growth_per_step"]
    rate = "" if g is None else f", x{g:.4g} per step"
    if res["diverged"]:
        console.print(f"verdict: DIVERGES (the error grows{rate}; final error {res['final']:.3g})")
    else:
        pm = (
            "" if res["noise_floor_std_error"] is None else f" ± {res['noise_floor_std_error']:.2g}"
        )
        where = "the last quarter" if lost is None else f"the last quarter of steps 0..{lost - 1}"
        console.print(
            f"verdict: settles at a noise floor of {res['noise_floor']:.4g}{pm} "
            f"(mean of {where}; a floor, not zero)"
        )
    if lost is not None:
        console.print(
            f"precision lost from step {lost}: absolute coordinates grow as rho(A)^k and the "
            "error past it is rounding, not the loop (--frame leader has no such limit)"
        )
