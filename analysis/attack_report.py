"""What each fault model did in a recorded run, against what its law says.

From the record alone (every drop names its models, every delivered packet its delay):

- markov: the measured loss rate (attacked unit-steps while active) against the stationary
  (r loss_good + p loss_bad) / (p + r), and the burst-length histogram against the geometric
  law r (1 - r)^(l - 1) (exact for loss_good = 0, loss_bad = 1);
- budget: the measured share of attacked steps against the bound min(1, 1/T), and whether both
  budgets held over every window (by the exact recursion of testudo.agents.attack_models);
- delay: the histogram of the delivered packets' delays against the model's law;
- plugin ([[attack.plugin]]): per unit the longest burst against the declared bound d, the
  duration budget over every window when one is declared, the units the framework clipped,
  and whether the attacker saw the true states (an omniscient bound);
- schedule ([[attack.schedule]], a worst case's witness among them): whether the record
  dropped every packet of its pattern, its longest burst against d, and the RMS error's
  measured growth per step over the run's second half (a witness grows at its rho_low);
- every model: the mean formation error on the steps it attacked (or, for delay, was active)
  and on the others.
"""

from __future__ import annotations

import math

import numpy as np

from testudo.agents.attack_theory import delay_mean
from testudo.analysis.reader import RunData
from testudo.model.attack_config import BudgetDoS, DelayModel, MarkovLoss
from testudo.model.attack_schedule import Schedule, longest_burst, schedule_name
from testudo.model.attacker import PluginAttack

_EPS = 1e-9


def model_hits(run: RunData, m: MarkovLoss | BudgetDoS | PluginAttack) -> np.ndarray:
    """[unit, step] bool: the model attacked the unit (receiver or link) at the step, from
    the proxy's record (proxy/step `hits`)."""
    units = m.reach.units
    pos = {(u,) if isinstance(u, int) else tuple(u): i for i, u in enumerate(units)}
    hits = np.zeros((len(units), run.steps), dtype=bool)
    for k, u in run.model_hits.get(m.name, []):
        if u in pos:
            hits[pos[u], k] = True
    return hits


def bursts(flags: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True in each row, concatenated."""
    out = []
    for row in np.atleast_2d(flags):
        padded = np.concatenate([[0], row.astype(np.int8), [0]])
        edges = np.flatnonzero(np.diff(padded))
        out.append(edges[1::2] - edges[::2])
    return np.concatenate(out) if out else np.zeros(0, dtype=int)


def budget_held(a: np.ndarray, m: BudgetDoS) -> bool:
    """Both budgets over every window of one unit's attack sequence (the exact recursion)."""
    dur = ons = 0.0
    prev = False
    rate_o = 1.0 / m.tau_D
    for hit in a.tolist():
        dur = dur + hit - 1.0 / m.T
        onset = hit and not prev
        ons = ons + onset - rate_o
        if dur > m.kappa + _EPS or ons > m.eta + _EPS:
            return False
        dur, ons, prev = max(dur, 0.0), max(ons, 0.0), hit
    return True


def _window(run: RunData, m) -> np.ndarray:
    steps = np.arange(run.steps)
    stop = run.steps if m.reach.stop is None else m.reach.stop
    return (steps >= m.reach.start) & (steps < stop)


def _f(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _error_split(ms: np.ndarray, on: np.ndarray) -> dict:
    return {
        "ms_error_attacked": _f(ms[on].mean()) if on.any() else None,
        "ms_error_other": _f(ms[~on].mean()) if (~on).any() else None,
    }


def _histogram(values: np.ndarray, top: int) -> list[int]:
    return np.bincount(np.minimum(values, top), minlength=top + 1).tolist()


def model_report(run: RunData, ms: np.ndarray) -> list[dict]:
    """One entry per fault model of the run's scenario (empty without models)."""
    out = []
    for m in run.scenario.attack.models:
        active = _window(run, m)
        row: dict = {"name": m.name, "kind": type(m).__name__, "active_steps": int(active.sum())}
        if isinstance(m, DelayModel):
            pairs = set(m.reach.links) if m.reach.scope == "link" else None
            cols = [
                j
                for j, e in enumerate(run.scenario.edges)
                if (pairs is not None and (e.sender, e.receiver) in pairs)
                or (pairs is None and e.receiver in m.reach.targets)
            ]
            sent = np.flatnonzero(active)
            d = run.delay[np.ix_(sent, cols)] if cols else np.zeros((0, 0), dtype=int)
            d = d[d >= 0].astype(int)
            top = max(m.max_delay, 0)
            row.update(
                {
                    "kind": "delay",
                    "delivered": int(d.size),
                    "delay_histogram": _histogram(d, top),
                    "delay_law": delay_law(m),
                    "mean_delay": _f(d.mean()) if d.size else None,
                    "mean_delay_law": delay_mean(m),
                    "in_flight_at_end": int(run.in_flight[-1]) if run.steps else 0,
                    **_error_split(ms, active),
                }
            )
            out.append(row)
            continue
        hits = model_hits(run, m)
        on_any = hits.any(axis=0)
        measured = float(hits[:, active].mean()) if active.any() and hits.size else 0.0
        lengths = bursts(hits[:, active]) if hits.size else np.zeros(0, dtype=int)
        row["measured_rate"] = measured
        row["longest_burst"] = int(lengths.max(initial=0))
        if isinstance(m, MarkovLoss):
            top = 12
            hist = [int(np.sum(lengths == k)) for k in range(1, top)] + [
                int(np.sum(lengths >= top))
            ]
            law = None
            if m.mean_burst is not None:
                law = [m.r * (1 - m.r) ** (k - 1) for k in range(1, top)] + [(1 - m.r) ** (top - 1)]
            row.update(
                {
                    "kind": "markov",
                    "loss_rate_law": m.loss_rate,
                    "mean_burst": _f(lengths.mean()) if lengths.size else None,
                    "mean_burst_law": m.mean_burst,
                    "burst_histogram": hist,  # lengths 1..11, then 12 and longer
                    "burst_law": law,
                }
            )
        else:
            row.update(
                {
                    "kind": "budget",
                    "rate_bound": m.rate_bound,
                    "bounds_held": all(budget_held(h, m) for h in hits),
                }
            )
        row.update(_error_split(ms, on_any))
        out.append(row)
    out += [plugin_row(run, p, ms) for p in run.scenario.attack.plugin]
    out += [schedule_row(run, i, s, ms) for i, s in enumerate(run.scenario.attack.schedule)]
    return out


def schedule_row(run: RunData, index: int, s: Schedule, ms: np.ndarray) -> dict:
    """What an [[attack.schedule]] table did, from the record: its pattern's packets dropped
    (fate 0) on its edges at its steps, and the error's growth over the second half."""
    sc = run.scenario
    cols = [j for j, e in enumerate(sc.edges)
            if ((e.sender, e.receiver) in s.links if s.scope == "link"
                else e.receiver in s.agents)]  # fmt: skip
    on = np.array([s.active(k) for k in range(run.steps)], dtype=bool)
    fates = run.fate[np.ix_(np.flatnonzero(on), cols)] if cols else np.zeros((0, 0))
    half = ms[run.steps // 2 :]
    good = np.isfinite(half) & (half > 0)
    growth = None
    if good.sum() >= 2:
        slope = np.polyfit(np.flatnonzero(good), np.log(half[good]), 1)[0]
        growth = _f(np.exp(slope / 2))  # ||e|| per step: half the slope of log ||e||^2
    return {
        "name": schedule_name(index),
        "kind": "schedule",
        "scope": s.scope,
        "units": [list(q) for q in s.links] if s.scope == "link" else list(s.agents),
        "period": s.period,
        "steps": sorted(s.steps),
        "scheduled_steps": int(on.sum()),
        "packets_scheduled": int(fates.size),
        "packets_dropped": int(np.sum(fates == 0)),
        "as_scheduled": bool(np.all(fates == 0)),
        "longest_burst": longest_burst(s.period, s.steps, s.repeat),
        "max_burst": sc.attack.max_burst,
        "rms_growth_second_half": growth,
        **_error_split(ms, on),
    }


def plugin_row(run: RunData, p: PluginAttack, ms: np.ndarray) -> dict:
    """What a plug-in attacker did, from the record: the budget it was held to, proven."""
    active = _window(run, p)
    hits = model_hits(run, p)
    names = [str(u) if isinstance(u, int) else f"{u[0]}->{u[1]}" for u in p.reach.units]
    longest = {n: int(bursts(h).max(initial=0)) for n, h in zip(names, hits, strict=True)}
    budget = None
    if p.kappa is not None:
        assert p.T is not None
        budget = all(budget_held(h, BudgetDoS(p.name, p.reach, p.kappa, p.T)) for h in hits)
    return {
        "name": p.name,
        "kind": "plugin",
        "attacker": p.spec.name,
        "sees": p.sees,
        "omniscient": p.omniscient,
        "active_steps": int(active.sum()),
        "measured_rate": float(hits[:, active].mean()) if active.any() and hits.size else 0.0,
        "max_burst": p.max_burst,
        "longest_burst": longest,
        "burst_bound_held": all(v <= p.max_burst for v in longest.values()),
        "budget": None if p.kappa is None else {"kappa": p.kappa, "T": p.T},
        "budget_held": budget,
        "clipped": len(run.model_clipped.get(p.name, [])),
        **_error_split(ms, hits.any(axis=0)),
    }


def delay_law(m: DelayModel) -> list[float]:
    """P(tau = t) for t = 0..max_delay."""
    top = m.max_delay
    if m.distribution == "fixed":
        return [1.0 if t == m.steps else 0.0 for t in range(top + 1)]
    if m.distribution == "uniform":
        return [1.0 / (top + 1)] * (top + 1)
    q = m.mean / (1 + m.mean)
    law = [(1 - q) * q**t for t in range(top)]
    return [*law, q**top]  # the cap takes the tail


def report_rows(models: list[dict]) -> list[tuple[str, str]]:
    """Text lines for `testudo analyze`: one per model."""
    rows = []
    for r in models:
        err = r.get("ms_error_attacked")
        tail = "" if err is None else f"; formation error {err:.4g} while it attacked"
        if r["kind"] == "markov":
            burst = r["mean_burst"]
            law = r["mean_burst_law"]
            rate, law_rate = r["measured_rate"], r["loss_rate_law"]
            rows.append((r["name"], f"loss {rate:.4f} (law {law_rate:.4f}), "
                         f"mean burst {'-' if burst is None else f'{burst:.3g}'}"
                         f" (law {'-' if law is None else f'{law:.3g}'}){tail}"))  # fmt: skip
        elif r["kind"] == "plugin":
            held = "held" if r["burst_bound_held"] else "BROKEN"
            if r["budget_held"] is not None:
                held += ", budget " + ("held" if r["budget_held"] else "BROKEN")
            omni = " [sees the true states: an omniscient bound]" if r["omniscient"] else ""
            top = max(r["longest_burst"].values(), default=0)
            rows.append((r["name"], f"{r['attacker']} (sees {r['sees']}){omni}: attacked "
                         f"{r['measured_rate']:.4f} of unit-steps, longest burst {top} "
                         f"(d = {r['max_burst']}: {held}), {r['clipped']} asks clipped"
                         f"{tail}"))  # fmt: skip
        elif r["kind"] == "schedule":
            held = "as scheduled" if r["as_scheduled"] else "NOT ALL DROPPED"
            g = r["rms_growth_second_half"]
            grow = "" if g is None else f"; RMS error x{g:.6g} per step over the second half"
            rows.append((r["name"], f"{r['scope']} {r['units']} at steps {r['steps']} of every "
                         f"{r['period']}: {r['packets_dropped']} of {r['packets_scheduled']} "
                         f"packets dropped ({held}), longest burst {r['longest_burst']} "
                         f"(d = {r['max_burst']}){grow}{tail}"))  # fmt: skip
        elif r["kind"] == "budget":
            held = "both bounds held" if r["bounds_held"] else "A BOUND WAS BROKEN"
            rows.append((r["name"], f"attacked {r['measured_rate']:.4f} of unit-steps (bound "
                         f"{r['rate_bound']:.4g}), longest burst {r['longest_burst']}, "
                         f"{held}{tail}"))  # fmt: skip
        else:
            mean = r["mean_delay"]
            rows.append((r["name"], f"{r['delivered']} packets delayed by "
                         f"{'-' if mean is None else f'{mean:.3g}'} steps on average (law "
                         f"{r['mean_delay_law']:.3g}), histogram {r['delay_histogram']}, "
                         f"{r['in_flight_at_end']} in flight at the end"))  # fmt: skip
    return rows
