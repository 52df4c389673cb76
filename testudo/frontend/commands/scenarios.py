"""`testudo scenarios`: the scenarios that ship with testudo, one line each."""

from __future__ import annotations

from testudo.model.scenario import load_scenario, shipped_scenarios


def scenarios() -> int:
    """List the shipped scenarios: name and description, one line each.

    Every command that takes SCENARIO accepts these names (`testudo run paper-example-1`);
    a path that exists wins over a shipped name.
    """
    paths = shipped_scenarios()
    width = max(len(p.stem) for p in paths)
    for p in paths:
        print(f"{p.stem:<{width}}  {load_scenario(p).description}")
    return 0
