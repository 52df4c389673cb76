"""Tables of a run as rows of strings (for the terminal and the HTML report), and the report.

The HTML report is one self-contained file: figures inlined as base64 PNG data, no
stylesheet, script or image fetched from anywhere.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

from testudo.analysis.attack_report import report_rows

SUMMARY_HEADERS = ("quantity", "value")
AGENT_HEADERS = (
    "agent",
    "final e_i",
    "floor",
    "est RMSE",
    "attacked",
    "burst",
    "to/ok/drop",
    "blackout RMSE",
    "settled",
    "lost->back",
)


def _g(v, fmt: str = ".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return format(v, fmt)
    return str(v)


def _lost(events: list, limit: int = 4) -> str:
    if not events:
        return "never lost"
    shown = [f"{a}->{'end' if b is None else b}" for a, b in events[:limit]]
    more = f" (+{len(events) - limit})" if len(events) > limit else ""
    return ", ".join(shown) + more


def window_rows(m: dict) -> list[list[str]]:
    """Mean-square consensus error per step window, then per follower."""
    fol = [a for a in m["per_agent"] if m["per_agent"][a]["role"] == "follower"]
    rows = []
    for w, (lo, hi) in enumerate(m["windows"]):
        per = [_g(m["per_agent"][a]["formation_error_windows"][w]) for a in fol]
        rows.append([f"{lo}..{hi - 1}", _g(m["ms_windows"][w]), *per])
    return rows


def window_headers(m: dict) -> list[str]:
    """The header of the formation-error-by-window table: steps, mean, e_i per follower.

    Args:
        m: a run's analysis (testudo.analysis.metrics.analyse).
    """
    fol = [a for a in m["per_agent"] if m["per_agent"][a]["role"] == "follower"]
    return ["steps", "mean", *[f"e_{a}" for a in fol]]


def agent_rows(m: dict) -> list[list[str]]:
    """One row per agent: role, messages sent/delivered/dropped (and missing), errors.

    Args:
        m: a run's analysis (testudo.analysis.metrics.analyse).
    """
    rows = []
    for a, r in m["per_agent"].items():
        msg = r["messages"]
        counts = f"{msg['sent_to']}/{msg['delivered']}/{msg['dropped']}"
        if msg["missing"]:
            counts += f" ({msg['missing']} missing)"
        if r["role"] == "leader":
            rows.append(
                [f"{a} lead", "-", "-", _g(r["estimation_rmse"]), "-", "-", "-", "-", "-", "-"]
            )
            continue
        f = r["formation"]
        rows.append(
            [
                a,
                _g(r["final_error"]),
                _g(r["noise_floor"]),
                _g(r["estimation_rmse"]),
                _g(r["attack_rate"], ".3f"),
                str(r["max_burst"]),
                counts,
                _g(r["blackout"]["prediction_rmse"]),
                _g(f["settled_at"]) if f["settled_at"] is not None else "never",
                _lost(f["lost"]),
            ]
        )
    return rows


def summary_rows(m: dict) -> list[list[str]]:
    """The (label, value) rows of the run's summary table: run, scenario, attack, proxy,
    Theorem 1.

    Args:
        m: a run's analysis (testudo.analysis.metrics.analyse).
    """
    att, px, th = m["attack"], m["proxy"], m["theorem1"]
    rows = [
        ["run", f"{m['run_id']} ({m['source'] or 'unknown source'})"],
        ["scenario", f"{m['scenario']} (compensation {m['compensation']}, seed {m['seed']})"],
        ["controller", m["controller"]],
        *(["attacker", line] for line in m.get("attackers", [])),
        ["steps analysed", f"{m['steps']}" + ("" if m["complete"] else " (salvaged)")],
        ["noise floor (mean of last quarter)", _g(m["noise_floor"])],
        ["final ms error", _g(m["final"])],
        ["diverged", _g(m["diverged"])],
        [
            "float64 precision horizon",
            "none"
            if m.get("precision_horizon") is None
            else f"step {m['precision_horizon']}"
            + (
                ": precision lost from there (rounding of the absolute states)"
                if m.get("precision_lost_from") is not None
                else " (after the run's last step)"
            ),
        ],
        [
            "attack rate: nominal / effective / measured",
            f"{att['probability']:.3f} / {att['rate_effective']:.3f} / {att['rate_measured']:.3f}",
        ],
        ["longest burst (bound d)", f"{att['longest_burst']} ({att['max_burst_bound']})"],
        [
            "proxy: sent / dropped / delivered",
            f"{px['sent']} / {px['dropped']} / {px['delivered']}"
            + ("" if px["balanced"] else "  (sent != dropped + delivered!)"),
        ],
        ["out of formation when e_i >", f"{m['out_factor']:g} x its noise floor"],
    ]
    if th.get("available"):
        verdict = "holds" if th["schur"] else "FAILS"
        rows.append(
            [
                "Theorem 1",
                f"{verdict}: rho(A_x) = {th['rho_closed_loop']:.4g}, "
                f"rho(A - K C_bar A) = {th['rho_observer']:.4g}",
            ]
        )
        rows.append(["the run", _did(m, th)])
    else:
        rows.append(["Theorem 1", th.get("note", "not available")])
    return rows


def _did(m: dict, th: dict) -> str:
    """What the run did, next to what Theorem 1 predicts."""
    said = (m.get("growth") or {}).get("text")
    if m["diverged"]:
        out = "diverged" + (" (as Theorem 1's failure suggests)" if not th["schur"] else "")
        return out + (f"; {said}" if said else "")
    out = f"settled at a noise floor of {_g(m['noise_floor'])} (a floor, not zero)"
    return out + (f"; {said}" if said else "")


def _table(headers, rows) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


_CSS = (
    "body{font-family:sans-serif;margin:2em;max-width:70em}"
    "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:2px 8px;"
    "font-size:90%}th{background:#eee}pre{background:#f6f6f6;padding:1em;overflow:auto}"
    "img{max-width:100%}.warn{color:#a40}"
)


def write_html(m: dict, figures: dict[str, Path], scenario_text: str, path: Path) -> Path:
    """One self-contained HTML report: tables, inlined figures, the scenario text."""
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>testudo run {html.escape(m['run_id'])}</title><style>{_CSS}</style></head><body>",
        f"<h1>Run {html.escape(m['run_id'])}: {html.escape(m['scenario'])}</h1>",
    ]
    parts += [f"<p class='warn'>warning: {html.escape(w)}</p>" for w in m["warnings"]]
    parts.append("<h2>Summary</h2>" + _table(SUMMARY_HEADERS, summary_rows(m)))
    parts.append("<h2>Per agent</h2>" + _table(AGENT_HEADERS, agent_rows(m)))
    if timing_rows(m):
        parts.append("<h2>Timing</h2>" + _table(SUMMARY_HEADERS, timing_rows(m)))
    if m.get("attack_models"):  # the fault models, plug-ins and schedules, one line each
        parts.append(
            "<h2>Attack models</h2>"
            + _table(("model", "what it did"), report_rows(m["attack_models"]))
        )
    parts.append(
        "<h2>Mean-square formation error by window</h2>" + _table(window_headers(m), window_rows(m))
    )
    parts.append("<h2>Figures</h2>")
    for name, fig in figures.items():
        data = base64.b64encode(Path(fig).read_bytes()).decode()
        parts.append(
            f"<h3>{html.escape(name)}</h3><img alt='{name}' src='data:image/png;base64,{data}'>"
        )
    parts.append(f"<h2>Scenario</h2><pre>{html.escape(scenario_text)}</pre></body></html>")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(parts), encoding="utf-8")
    return path


def timing_rows(m: dict) -> list[list[str]]:
    """The run's timing (analysis/timing.py): mode, late rate, then its sentences."""
    t = m.get("timing")
    if not t:
        return []
    rows = [["mode", t["mode"] + ("" if t["mode"] == "lockstep" else
             f" (period {t['period_ms']:g} ms, deadline {t['deadline']:g}, late = "
             f"{t['late']!r}, {t['clock']} clock)")],
            ["late rate", _g(t["late_rate"], ".3f")]]  # fmt: skip
    rows += _hop_rows(t)
    rows += [["", s] for s in t["sentences"]]
    return rows


def _hop_rows(t: dict) -> list[list[str]]:
    """The testbed's own latency, each hop's and each agent process's CPU per step
    (analysis/hops.py); none for a record without stamps."""
    if t.get("testbed_latency_ms_p50") is None:
        return []
    rows = [
        [
            "testbed latency",
            f"p50 {t['testbed_latency_ms_p50']:.3g} ms, p99 "
            f"{t['testbed_latency_ms_p99']:.3g} ms (the trip less the attack's hold)",
        ]
    ]
    for h in t["per_hop"]:
        if h["ms_p50"] is not None:
            rows.append([f"hop {h['hop']}", f"p50 {h['ms_p50']:.3g} ms, p99 {h['ms_p99']:.3g} "
                         f"ms, max {h['ms_max']:.3g} ms"])  # fmt: skip
    for c in t["cpu_ms_per_step"] or []:
        if c["ms_p50"] is not None:
            who = ",".join(map(str, c["agents"]))
            rows.append([f"CPU per step, agents {who}",
                         f"p50 {c['ms_p50']:.3g} ms, mean {c['ms_mean']:.3g} ms"])  # fmt: skip
    return rows
