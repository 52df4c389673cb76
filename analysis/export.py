"""Tidy CSV tables of a run, for pandas / polars users (`testudo analyze --export DIR`).

- states.csv: one row per agent and step: step, t, agent, attacked, x0.., z0.., x_hat0.., u0..
  (with [view] state_names = ["speed", ...]: x_speed.., z_speed.., x_hat_speed.. instead)
- messages.csv: one row per packet: step (sent), sender, receiver, fate (delivered / dropped /
  in_flight at the end / missing when the inbox record was not recorded), delay (steps late,
  delivered packets only) and dropped_by (the attacking models, "+"-joined).

Floats are written with repr(), which round-trips exactly through float().
"""

from __future__ import annotations

import csv
from pathlib import Path

from testudo.analysis.reader import RunData

FATES = {1: "delivered", 0: "dropped", 2: "in_flight", -1: "missing"}


def state_columns(run: RunData) -> list[str]:
    """The CSV header of the states: step, t, agent, attacked, then x, z and x_hat by component
    (the scenario's state names when it has them).

    Args:
        run: the run (testudo.analysis.reader.RunData).
    """
    named = run.scenario.state_names
    cols = ["step", "t", "agent", "attacked"]
    for prefix in ("x", "z", "x_hat"):
        if named is None:
            cols += [f"{prefix}{c}" for c in range(run.x.shape[2])]
        else:
            cols += [f"{prefix}_{name}" for name in named]
    return cols + [f"u{c}" for c in range(run.u.shape[2])]


def export_csv(run: RunData, out_dir: Path) -> dict[str, Path]:
    """Write states.csv and messages.csv into `out_dir`; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dt = run.scenario.run.dt
    states = out / "states.csv"
    with open(states, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(state_columns(run))
        arrays = (run.x, run.z, run.x_hat, run.u)
        for k in range(run.steps):
            for a in range(run.x.shape[1]):
                row = [k, repr(k * dt), a, int(run.attacked[k, a])]
                for arr in arrays:
                    row += [repr(float(v)) for v in arr[k, a]]
                w.writerow(row)
    messages = out / "messages.csv"
    with open(messages, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "sender", "receiver", "fate", "delay", "dropped_by"])
        edges = run.scenario.edges
        by = {(k, e): "+".join(names) for k, e, _, names in run.drops}
        for k in range(run.steps):
            for j, e in enumerate(edges):
                fate = int(run.fate[k, j])
                late = int(run.delay[k, j]) if fate == 1 else ""
                w.writerow([k, e.sender, e.receiver, FATES[fate], late, by.get((k, j), "")])
    return {"states": states, "messages": messages}
