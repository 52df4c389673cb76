"""The numbers of one recorded run: what the formation did and what the network did to it.

- Consensus error (Definition 1, with offsets): e_i(k) = ||z_i(k) - z_0(k) - f_i||^2 from the
  recorded state channels; `ms_consensus_error[k]` is its mean over the followers. With noise
  it settles at a positive floor (mean over the last quarter), not at zero.
- In/out of formation: follower i is *out* at step k when e_i(k) > 10 x its reference level,
  the reference being its noise floor, or, for a run that diverges (no floor), the lowest
  moving mean of e_i over T/20 steps. `settled_at` is the first step in formation, `lost` the
  later intervals [lost, regained) out of it (regained None: still out at the end).
- Estimation: RMSE of x^_i(k|k) against z_i(k) (the observer (6) estimates the delay-free state).
- Blackouts: receiver i's belief x*_j of each in-neighbour j is replayed with the agents' own
  predictor (7)-(8) from the recorded packets and fates; its error against z_j(k) is measured
  on the steps where j's packet to i was dropped.
- Attacks as received: rate and longest burst of alpha_i(k) from proxy/step; message counts
  per receiver from the inbox channel (sent to i = delivered + dropped).
"""

from __future__ import annotations

import math

import numpy as np

from testudo.agents.dos import effective_attack_rate
from testudo.agents.measures import formation_errors as _formation_errors
from testudo.agents.measures import growth_cause, judge, noise_floor, offsets_of, windows
from testudo.agents.precision import precision_horizon
from testudo.agents.predictor import NeighbourPredictor
from testudo.agents.theory import check_theorem1, spectral_radius
from testudo.agents.transform import DelayFreeTransform
from testudo.analysis.attack_report import model_report
from testudo.analysis.detector_report import deception_report, detector_report
from testudo.analysis.reader import RunData
from testudo.analysis.timing import timing_report
from testudo.model.attacker import plugin_line
from testudo.model.controller import describe
from testudo.model.scenario import Scenario

OUT_FACTOR = 10.0


def formation_errors(run: RunData) -> np.ndarray:
    """e_i(k) = ||z_i - z_0 - f_i||^2, [step, follower] (column 0 is agent 1)."""
    return _formation_errors(run.z, offsets_of(run.scenario))


def longest_run(flags: np.ndarray) -> int:
    """Length of the longest run of True in a 1-d bool array."""
    best = cur = 0
    for f in flags.tolist():
        cur = cur + 1 if f else 0
        best = max(best, cur)
    return best


def intervals(flags: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of every run of True."""
    padded = np.concatenate(([False], flags, [False])).astype(np.int8)
    d = np.diff(padded)
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _reference(e: np.ndarray, run_diverged: bool) -> float:
    if not run_diverged:
        return noise_floor(e)
    w = max(1, len(e) // 20)
    finite = np.where(np.isfinite(e), e, np.inf)
    moving = np.convolve(finite, np.ones(w) / w, mode="valid")
    return float(np.min(moving))


def formation_events(e: np.ndarray, threshold: float) -> dict:
    """settled_at and the [lost, regained) intervals of one follower's error series."""
    with np.errstate(invalid="ignore"):
        out = ~(e <= threshold)  # NaN counts as out
    inside = np.flatnonzero(~out)
    if inside.size == 0:
        return {"threshold": threshold, "settled_at": None, "lost": []}
    first = int(inside[0])
    lost = [[a + first, b + first] for a, b in intervals(out[first:])]
    if lost and lost[-1][1] == len(e):
        lost[-1][1] = None
    return {"threshold": threshold, "settled_at": first, "lost": lost}


def blackout_errors(run: RunData) -> dict[int, dict]:
    """Per receiver: squared error of its belief x*_j against z_j(k), on dropped steps.

    Replays :class:`testudo.agents.predictor.NeighbourPredictor` (the agents' own code) on the
    recorded packets; returns {receiver: {"sq": [...], "age": [...], "steps": [...]}}.
    """
    sc = run.scenario
    b_bar = DelayFreeTransform(sc.dynamics).B_bar
    out: dict[int, dict] = {}
    edges_to: dict[int, list[tuple[int, int]]] = {}
    for idx, e in enumerate(sc.edges):
        edges_to.setdefault(e.receiver, []).append((idx, e.sender))
    arrivals: dict[tuple[int, int], int] = {}  # (edge, step it arrived) -> newest step sent
    for sent, idx in zip(*np.nonzero(run.fate == 1), strict=True):
        key = (int(idx), int(sent + run.delay[sent, idx]))
        arrivals[key] = max(arrivals.get(key, -1), int(sent))
    for r, ins in sorted(edges_to.items()):
        pred = NeighbourPredictor(sc.dynamics.A, b_bar, sc.leader_input, sc.compensation)
        sq, age, steps = [], [], []
        for k in range(run.steps):
            for idx, s in ins:
                fate = run.fate[k, idx]
                got = arrivals.get((idx, k))
                if got is not None and pred.newer(s, got):
                    pred.receive(s, got, run.packet_x_hat[got, s], run.packet_u_prev[got, s])
                est = pred.estimate(s, k)
                if fate == 0 and est is not None:
                    d = est - run.z[k, s]
                    sq.append(float(d @ d))
                    age.append(int(pred.staleness(s, k)))
                    steps.append(k)
        out[r] = {"sq": np.array(sq), "age": np.array(age, dtype=int), "steps": np.array(steps)}
    return out


THEOREM_KEYS = (
    "schur",
    "rho_closed_loop",
    "rho_observer",
    "closed_loop_schur",
    "observer_schur",
    "worst_follower",
    "attack_rate_nominal",
    "attack_rate_effective",
    "max_burst",
    "failures",
)


def theorem1(scenario) -> dict:
    """The scenario's Theorem 1 verdict as `testudo check` computes it (agents.theory)."""
    res = check_theorem1(scenario).to_json()
    return {"available": True, **{k: res[k] for k in THEOREM_KEYS if k in res}}


def _f(v: float) -> float | None:
    """A float for strict JSON: None stands for NaN and infinity (a diverged run)."""
    v = float(v)
    return v if math.isfinite(v) else None


def analyse(run: RunData, *, out_factor: float = OUT_FACTOR, blackout: dict | None = None) -> dict:
    """Every number of one run, JSON-ready (the keys `testudo analyze --json` prints): the run's
    verdict and windows here, each agent's row (_agent_row), the attack's and the proxy's
    totals (_attack_totals, _proxy_totals), and the reports of the other modules.

    Args:
        run: the run's record.
        out_factor: an agent is out of formation above this many times its reference error.
        blackout: the prediction errors of dropped packets (blackout_errors), if computed.
    """
    sc, T = run.scenario, run.steps
    e = formation_errors(run)
    with np.errstate(invalid="ignore"):
        ms = e.mean(axis=1)
    # Runs are in absolute coordinates: past the float64 horizon K the error is rounding.
    if "precision_horizon" in run.run_info:
        horizon = run.run_info["precision_horizon"]
    else:  # a file from before the key existed
        horizon = precision_horizon(sc).step
    verdict = judge(ms, horizon, "absolute")
    valid, run_div = verdict["valid_steps"], verdict["diverged"]
    growth = growth_cause(ms, horizon, spectral_radius(np.array(sc.dynamics.A)))
    wins = windows(T)
    est_sq = np.sum((run.x_hat - run.z) ** 2, axis=-1)  # [step, agent]
    blackout = blackout_errors(run) if blackout is None else blackout
    per_agent = {}
    for a in sc.agents:
        per_agent[str(a.id)] = _agent_row(
            run, a.id, e, est_sq, blackout, valid, run_div, out_factor
        )
    return {
        "run_id": run.run_id,
        "files": list(run.paths),
        "source": run.run_info.get("source"),
        "scenario": sc.name,
        "compensation": sc.compensation,
        "controller": describe(sc.controller),
        "controller_params": {} if sc.controller is None else sc.controller.plain_params,
        **({"attackers": [plugin_line(p) for p in sc.attack.plugin]} if sc.attack.plugin else {}),
        "seed": sc.run.seed,
        "dt": sc.run.dt,
        "steps": T,
        "complete": run.complete,
        "warnings": list(run.warnings),
        "messages_read": run.messages,
        "ms_consensus_error": [_f(v) for v in ms],
        "windows": [[lo, hi] for lo, hi in wins],
        "ms_windows": [_f(np.mean(ms[lo:hi])) for lo, hi in wins],
        "noise_floor": _f(noise_floor(ms[:valid])),
        "final": _f(ms[-1]),
        "diverged": run_div,
        "precision_horizon": horizon,
        "precision_lost_from": verdict["precision_lost_from"],
        "growth": growth,
        "out_factor": out_factor,
        "attack": _attack_totals(sc, per_agent),
        "proxy": _proxy_totals(run),
        "per_agent": per_agent,
        "attack_models": model_report(run, ms),
        "deception": deception_report(run),
        "detector": detector_report(run),
        "theorem1": theorem1(sc),
        "timing": timing_report(run),
    }


def _agent_row(
    run: RunData,
    i: int,
    e: np.ndarray,
    est_sq: np.ndarray,
    blackout: dict,
    valid: int,
    run_div: bool,
    out_factor: float,
) -> dict:
    """Agent i's row of analyse's per_agent: its attack, estimation and messages; a follower's
    formation error too (e: [step, follower], est_sq: [step, agent])."""
    sc, T = run.scenario, run.steps
    ins = [j for j, edge in enumerate(sc.edges) if edge.receiver == i]
    fates = run.fate[:, ins] if ins else np.zeros((T, 0), dtype=np.int8)
    row: dict = {
        "role": "leader" if i == 0 else "follower",
        "attack_rate": float(run.attacked[:, i].mean()),
        "max_burst": longest_run(run.attacked[:, i]),
        "attacked_steps": int(run.attacked[:, i].sum()),
        "estimation_rmse": _f(np.sqrt(np.mean(est_sq[:, i]))),
        "messages": {
            "published": int(run.packets_sent[i]),
            "sent_to": int(np.sum(fates >= 0)),
            "delivered": int(np.sum(fates == 1)),
            "dropped": int(np.sum(fates == 0)),
            "missing": int(np.sum(fates < 0)),
            "in_flight": int(np.sum(fates == 2)),
        },
    }
    if i > 0:
        ei = e[:, i - 1]
        ref = _reference(ei[:valid], run_div)
        b = blackout.get(i, {"sq": np.array([]), "age": np.array([], dtype=int)})
        row.update(
            {
                "formation_error_windows": [_f(np.mean(ei[lo:hi])) for lo, hi in windows(T)],
                "final_error": _f(ei[-1]),
                "noise_floor": _f(noise_floor(ei[:valid])),
                "formation": formation_events(ei, out_factor * ref),
                "blackout": {
                    "dropped_packets": int(b["sq"].size),
                    "longest_age": int(b["age"].max()) if b["age"].size else 0,
                    "prediction_rmse": _f(np.sqrt(b["sq"].mean())) if b["sq"].size else None,
                },
            }
        )
    return row


def _attack_totals(sc: Scenario, per_agent: dict[str, dict]) -> dict:
    """analyse's attack: the scenario's DoS bounds and what the followers saw of it."""
    att = sc.attack
    followers = [str(a.id) for a in sc.agents[1:]]
    return {
        "probability": att.probability,
        "max_burst_bound": att.max_burst,
        "rate_effective": effective_attack_rate(att.probability, att.max_burst),
        "rate_measured": float(np.mean([per_agent[f]["attack_rate"] for f in followers])),
        "longest_burst": max(per_agent[f]["max_burst"] for f in followers),
    }


def _proxy_totals(run: RunData) -> dict:
    """analyse's proxy: its packet totals, and whether sent = dropped + delivered + in flight
    at every step."""
    return {
        "sent": int(run.sent.sum()),
        "dropped": int(run.dropped.sum()),
        "delivered": int(run.delivered.sum()),
        "in_flight": int(run.in_flight[-1]),
        "balanced": bool(
            np.all(
                np.cumsum(run.sent)
                == np.cumsum(run.dropped) + np.cumsum(run.delivered) + run.in_flight
            )
        ),
    }


COMPARE_ROWS = (
    ("controller", lambda r: r["controller"]),
    ("compensation", lambda r: r["compensation"]),
    ("seed", lambda r: r["seed"]),
    ("steps", lambda r: r["steps"]),
    ("attack rate (measured)", lambda r: r["attack"]["rate_measured"]),
    ("longest burst", lambda r: r["attack"]["longest_burst"]),
    ("noise floor", lambda r: r["noise_floor"]),
    ("final error", lambda r: r["final"]),
    ("mean error", lambda r: _mean([v for v in r["ms_consensus_error"] if v is not None])),
    ("diverged", lambda r: r["diverged"]),
    (
        "times out of formation",
        lambda r: sum(len(a["formation"]["lost"]) for a in _followers(r)),
    ),
    ("timing", lambda r: _timing(r, "mode")),
    ("late rate", lambda r: _timing(r, "late_rate")),
    ("late rule", lambda r: _timing(r, "late")),
    (
        "longest loss burst (attack plus late)",
        lambda r: max((x["longest_burst"] for x in _timing(r, "per_receiver") or []), default=None),
    ),
    ("detector", lambda r: (r.get("detector") or {}).get("kind", "none")),
    ("packets deceived", lambda r: sum(d["changed"] for d in r.get("deception", {}).values())),
    ("false-alarm rate", lambda r: (r.get("detector") or {}).get("false_alarm_rate")),
    ("detection rate", lambda r: (r.get("detector") or {}).get("detection_rate")),
    ("estimation RMSE (mean)", lambda r: _mean([a["estimation_rmse"] for a in _followers(r)])),
    (
        "blackout prediction RMSE (mean)",
        lambda r: _mean([a["blackout"]["prediction_rmse"] for a in _followers(r)]),
    ),
)


def _timing(r: dict, key: str):
    return (r.get("timing") or {}).get(key)


def _followers(r: dict) -> list[dict]:
    return [a for a in r["per_agent"].values() if a["role"] == "follower"]


def _mean(vals: list) -> float | None:
    vals = [v for v in vals if v is not None]
    return float(np.mean(vals)) if vals else None


def compare_table(results: list[dict]) -> list[tuple[str, list]]:
    """(metric, value per run) rows of `testudo compare`."""
    return [(name, [get(r) for r in results]) for name, get in COMPARE_ROWS]
