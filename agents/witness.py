"""The worst case's witness as a scenario: its random attack replaced by [[attack.schedule]].

`testudo check --worst-case --write-attack FILE.toml` writes it; `simulate` and `run` replay
it (the schedule is a forced attack of agents/dos.py, decided for every driver alike).
"""

from __future__ import annotations

from pathlib import Path

from testudo.agents import worst_budget
from testudo.agents.worst_case import Witness, WorstCase
from testudo.model.scenario import Scenario, parse_scenario


def witness_scenario(scenario: Scenario, witness: Witness, *, name: str | None = None) -> Scenario:
    """`scenario` with its random attack replaced by the witness: one [[attack.schedule]]
    per attacked receiver (or link, `scope = "link"`, for a link-scope witness), from step 0,
    for ever (its bursts are within d: the load checks). The [[attack.budget]] tables go: the
    witness keeps them, and their own attacks are not it."""
    if witness.scope == "receiver":
        rows = [{"agents": [u[0]], "period": witness.period, "steps": list(steps)}
                for u, steps in witness.attacked]  # fmt: skip
    else:
        rows = [{"scope": "link", "links": [list(u)], "period": witness.period,
                 "steps": list(steps)} for u, steps in witness.attacked]  # fmt: skip
    return scenario.replace(
        name=name or f"{scenario.name}-worst-case",
        attack={"probability": 0.0, "schedule": rows, "budget": None},
    )


def write_witness(scenario: Scenario, result: WorstCase, out_path: str | Path) -> Scenario:
    """Write the witness of `result` as a scenario file (a header says what it is) and
    return it reloaded."""
    out = Path(out_path)
    sc = witness_scenario(scenario, result.witness, name=out.stem)
    header = (
        f"# Written by `testudo check --worst-case --write-attack` from {scenario.path} "
        f"({scenario.name}):\n# the admissible schedule (bursts of at most {result.max_burst}"
        f"{worst_budget.within(scenario)}) "
        f"whose growth is rho_low = {result.rho_low:.6g} per step,\n# period "
        f"{result.witness.period}, in place of the random attack (probability = 0).\n"
    )
    text = header + sc.to_toml()
    reloaded = parse_scenario(text, str(out))
    out.write_text(text, encoding="utf-8")
    return reloaded
