"""The detector against the ground truth of a recorded run, and what the deceptions did.

The record holds both sides: each inbox lists the packets a deception attack changed (as
sent and as delivered, testudo.model.messages.Deceived) and each follower's state its detector's
verdicts (testudo.model.messages.Verdict). A verdict on a changed packet is a detection when it
rejects; on an unchanged one, a false alarm.

- false_alarm_rate: rejected / tested, over unchanged packets the test had degrees of freedom
  for (one accepted untested cannot be a false alarm, so it is left out);
- detection_rate: rejected / judged, over changed packets (one accepted untested is missed);
- per attack and receiver, the detection delay: steps from the attack's first changed packet
  on the edge to its first rejected one (None: never caught).

A replay of a consistent trajectory can pass a residual test unseen (Mo and Sinopoli): the
numbers say what this test caught, with no tuning after the fact.
"""

from __future__ import annotations

from testudo.analysis.reader import RunData


def _rate(num: int, den: int) -> float | None:
    return num / den if den else None


def _score(verdicts: list, truth: dict) -> dict:
    clean = [v for v in verdicts if (v[0], v[1], v[2]) not in truth and v[4] is not None]
    hit = [v for v in verdicts if (v[0], v[1], v[2]) in truth]
    alarms = sum(not v[5] for v in clean)
    caught = sum(not v[5] for v in hit)
    return {
        "false_alarm_rate": _rate(alarms, len(clean)),
        "detection_rate": _rate(caught, len(hit)),
        "tested_clean": len(clean),
        "false_alarms": alarms,
        "attacked": len(hit),
        "detected": caught,
        "untested": sum(v[4] is None for v in verdicts),
    }


def deception_report(run: RunData) -> dict:
    """Per deception attack: the changed packets, the edges, and (with a detector) how many
    of them the receivers' tests rejected, with the delay to the first rejection per edge."""
    by_packet = {(r, s, k): (names, src) for r, s, k, names, src in run.deceived}
    verdict = {(v[0], v[1], v[2]): v for v in run.verdicts}
    out = {}
    for d in run.scenario.attack.deceptions:
        mine = sorted(key for key, (names, _) in by_packet.items() if d.name in names)
        edges: dict[str, dict] = {}
        for r, s, k in mine:
            e = edges.setdefault(f"{s}->{r}", {"first": k, "changed": 0, "caught_at": None})
            e["changed"] += 1
            v = verdict.get((r, s, k))
            if v is not None and not v[5] and e["caught_at"] is None:
                e["caught_at"] = k
        for e in edges.values():
            e["detection_delay"] = None if e["caught_at"] is None else e["caught_at"] - e["first"]
        judged = [verdict[p] for p in mine if p in verdict]
        out[d.name] = {
            "kind": type(d).__name__.lower(),
            "changed": len(mine),
            "judged": len(judged),
            "detected": sum(not v[5] for v in judged),
            "detection_rate": _rate(sum(not v[5] for v in judged), len(judged)),
            "edges": edges,
        }
    return out


def detector_report(run: RunData) -> dict | None:
    """The `detector` object of `analyze --json` (None without a detector)."""
    cfg = run.scenario.detector
    if cfg.kind == "none":
        return None
    truth = {(r, s, k) for r, s, k, _, _ in run.deceived}
    verdicts = list(run.verdicts)
    per_receiver = {}
    for r in sorted({v[0] for v in verdicts}):
        per_receiver[str(r)] = {"nominal_false_alarm": cfg.false_alarm} | _score(
            [v for v in verdicts if v[0] == r], truth
        )
    return {
        "kind": cfg.kind,
        "nominal_false_alarm": cfg.false_alarm,
        **_score(verdicts, truth),
        "verdicts": len(verdicts),
        "per_receiver": per_receiver,
    }


def detector_rows(m: dict) -> list[tuple[str, str]]:
    """Rows of the detector and deception tables of `testudo analyze`."""
    rows = []
    det = m.get("detector")

    def pct(v: float | None) -> str:
        return "-" if v is None else f"{v:.4f}"

    if det is not None:
        rows.append((
            f"{det['kind']} detector",
            f"false alarms {det['false_alarms']}/{det['tested_clean']} = "
            f"{pct(det['false_alarm_rate'])} (nominal {det['nominal_false_alarm']}), "
            f"detected {det['detected']}/{det['attacked']} = {pct(det['detection_rate'])}, "
            f"untested {det['untested']}",
        ))  # fmt: skip
        for r, d in det["per_receiver"].items():
            rows.append((
                f"  receiver {r}",
                f"false alarms {pct(d['false_alarm_rate'])}, detected {d['detected']}/"
                f"{d['attacked']} = {pct(d['detection_rate'])}",
            ))  # fmt: skip
    for name, d in m.get("deception", {}).items():
        delays = [e["detection_delay"] for e in d["edges"].values()]
        caught = [x for x in delays if x is not None]
        text = f"{d['kind']}: {d['changed']} packets changed on {len(d['edges'])} edges"
        if det is not None:
            text += (
                f", detected {d['detected']}/{d['judged']} = {pct(d['detection_rate'])}, "
                f"delay to first rejection {caught if caught else 'never'}"
                + (f" ({len(delays) - len(caught)} edges never caught)" if len(caught) <
                   len(delays) else "")
            )  # fmt: skip
        rows.append((name, text))
    return rows
