"""A scenario as plain TOML data: built from arrays, changed key by key, written back, compared.

The loader (testudo.model.scenario) stays the one edge that validates: `Scenario.from_arrays`,
`scenario.replace` and `scenario.to_toml` go through TOML text, so a scenario built in Python
is checked exactly like a file and fails with the same one-line ScenarioError. This module
holds the plain-data side (no validation of its own): numpy to TOML values, the data of a
scenario's fields, the merge of changes, and the equality of two scenarios.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Mapping
from typing import Any

import numpy as np
import tomlkit

IGNORED = ("path", "text")  # where a scenario came from, not what it is


def plain(value: Any) -> Any:
    """numpy arrays and scalars, tuples and mappings as TOML-ready Python values."""
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    return value


def dumps(data: Mapping[str, Any]) -> str:
    """TOML text of plain data (tables for mappings, arrays of tables for lists of them)."""
    return tomlkit.dumps(plain(data))


def merge(data: dict[str, Any], changes: Mapping[str, Any]) -> dict[str, Any]:
    """`data` with `changes` applied: a mapping updates that table key by key, None removes
    the key, anything else replaces it."""
    out = dict(data)
    for key, value in changes.items():
        if value is None:
            out.pop(key, None)
        elif isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = plain(value)
    return out


def _edge(sender: int, receiver: int, weight: float) -> list[float]:
    return [sender, receiver] if weight == 1.0 else [sender, receiver, weight]


def data_of(sc: Any) -> dict[str, Any]:
    """The TOML data of a Scenario: its file's data with the typed fields written over it
    (steps and seed overrides, designed gains, a sweep's attack probability and burst)."""
    data = tomllib.loads(sc.text) if sc.text else {}
    d = sc.dynamics
    data["name"] = sc.name
    if sc.description or "description" in data:
        data["description"] = sc.description
    data["run"] = {"steps": sc.run.steps, "dt": sc.run.dt, "seed": sc.run.seed}
    data["dynamics"] = {
        "A": d.A, "B": d.B, "C": d.C, "input_delay": d.h1, "output_delay": d.h2,
        "Q": d.Q, "R": d.R, "P0": d.P0,
    }  # fmt: skip
    data["leader"] = {"x0": sc.agents[0].x0, "input": sc.leader_input}
    old = data.get("followers", [])
    followers = []
    for i, a in enumerate(sc.agents[1:]):
        f = {"x0": a.x0, "gain": a.gain}
        if np.any(a.offset) or (i < len(old) and "offset" in old[i]):
            f["offset"] = a.offset
        followers.append(f)
    data["followers"] = followers
    topology = dict(data.get("topology", {}))
    topology["edges"] = [_edge(e.sender, e.receiver, e.weight) for e in sc.edges]
    data["topology"] = topology
    attack = dict(data.get("attack", {}))
    if attack or sc.attack.probability > 0:
        attack["probability"] = sc.attack.probability
        attack["max_burst"] = sc.attack.max_burst
        for kind in ("inject", "replay", "plugin"):  # dos_only() drops them
            if not getattr(sc.attack, kind):
                attack.pop(kind, None)
        data["attack"] = attack
    protocol = dict(data.get("protocol", {}))
    protocol["compensation"] = sc.compensation
    if sc.detector.kind != "none" or "detector" in protocol:
        protocol["detector"] = sc.detector.kind
        protocol["false_alarm"] = sc.detector.false_alarm
    data["protocol"] = protocol
    return plain(data)


def same(a: Any, b: Any, *, top: bool = True) -> bool:
    """Two scenarios (or parts of them) equal in every field, arrays element by element;
    a scenario's path and text are not compared, a class by its qualified name."""
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        if type(a) is not type(b):
            return False
        return all(
            same(getattr(a, f.name), getattr(b, f.name), top=False)
            for f in dataclasses.fields(a)
            if not (top and f.name in IGNORED)
        )
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return bool(np.shape(a) == np.shape(b) and np.array_equal(a, b))
    if isinstance(a, tuple | list) and isinstance(b, tuple | list):
        return len(a) == len(b) and all(same(x, y, top=False) for x, y in zip(a, b, strict=True))
    if isinstance(a, type) and isinstance(b, type):
        return (a.__module__, a.__qualname__) == (b.__module__, b.__qualname__)
    return bool(a == b)
