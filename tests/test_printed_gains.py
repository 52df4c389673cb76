"""No acyclic topology rescues the paper's printed gains (README: what the paper really does).

On a graph without cycles A_x is block-triangular, so its spectrum is that of the diagonal
blocks A - w_i B_bar G_i, w_i = g_i + b_i > 0. For the printed G_2, G_3 and G_6 no weight makes
that block Schur, with either example's input delay.
"""

from __future__ import annotations

import numpy as np
import pytest

from testudo.agents.transform import DelayFreeTransform
from testudo.model.scenario import load_scenario


@pytest.mark.parametrize("name", ["paper-example-1", "paper-example-2"])
def test_printed_gains_2_3_6_are_not_stabilising_for_any_weight(scenario_dir, name) -> None:
    sc = load_scenario(scenario_dir / f"{name}.toml")
    A = np.asarray(sc.dynamics.A)
    B_bar = DelayFreeTransform(sc.dynamics).B_bar
    weights = np.concatenate([np.linspace(1e-3, 10, 4000), [20.0, 50.0, 100.0]])
    for i in (2, 3, 6):
        G = sc.agents[i].gain
        best = min(max(abs(np.linalg.eigvals(A - w * B_bar @ G))) for w in weights)
        assert best > 1.01, (i, best)
