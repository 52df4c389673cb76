"""What a bench figure is, and what every figure function sees."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any


@dataclasses.dataclass(frozen=True)
class Figure:
    """One measured figure and the baseline it is compared with (ratio = value / baseline)."""

    value: float
    unit: str
    baseline: float | None = None
    baseline_name: str = ""
    ratio: float | None = None
    note: str = ""


@dataclasses.dataclass
class Context:
    """What every figure function sees: the mode, the scenario and measurements so far."""

    quick: bool
    scenario: Path
    cache: dict[str, Any] = dataclasses.field(default_factory=dict)
