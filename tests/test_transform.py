"""The delay-free transformation (3)-(5) against the delayed plant (1), on random systems."""

from __future__ import annotations

import numpy as np
import pytest

from testudo.agents.core import AgentCore
from testudo.agents.transform import DelayFreeTransform
from testudo.model.scenario import Dynamics, load_scenario


def _random_dynamics(rng: np.random.Generator, n: int, m: int, l: int, h1: int, h2: int):
    while True:
        A = rng.normal(size=(n, n)) / np.sqrt(n) + 0.3 * np.eye(n)
        if abs(np.linalg.det(A)) > 0.2:
            break
    B, C = rng.normal(size=(n, m)), rng.normal(size=(l, n))
    Q, R = 1e-2 * np.eye(n), 1e-2 * np.eye(l)
    return Dynamics(A, B, C, h1, h2, Q, R, 1e-3 * np.eye(n))


@pytest.mark.parametrize("case", range(12))
def test_transformed_state_and_output_obey_the_delay_free_model(case: int) -> None:
    rng = np.random.default_rng(100 + case)
    n, m, l = rng.integers(1, 5), rng.integers(1, 3), rng.integers(1, 3)
    h1, h2 = rng.integers(0, 5), rng.integers(0, 5)
    dyn = _random_dynamics(rng, n, m, l, h1, h2)
    tr = DelayFreeTransform(dyn)
    A, B, C = dyn.A, dyn.B, dyn.C
    assert np.allclose(np.linalg.matrix_power(A, h1) @ tr.B_bar, B)
    assert np.allclose(tr.C_bar @ np.linalg.matrix_power(A, h2), C)
    T = 30
    u = rng.normal(size=(T, m))
    w = rng.normal(size=(T, n))
    v = rng.normal(size=(T, l))
    x = np.zeros((T + 1, n))
    x[0] = rng.normal(size=n)

    def u_at(j: int) -> np.ndarray:
        return u[j] if j >= 0 else np.zeros(m)  # (1): u(k) = 0 before k = 0

    for k in range(T):
        x[k + 1] = A @ x[k] + B @ u_at(k - h1) + w[k]

    def past(k: int) -> list[np.ndarray]:
        return [u_at(k - 1 - p) for p in range(max(h1 + h2, 1))]

    z = np.array([tr.z(x[k], past(k)) for k in range(T + 1)])
    scale = 1.0 + np.abs(z).max()
    for k in range(T):
        # (5): z(k+1) = A z(k) + B_bar u(k) + w(k), exactly.
        assert np.allclose(z[k + 1], A @ z[k] + tr.B_bar @ u[k] + w[k], atol=1e-9 * scale)
    for k in range(h2, T):
        y = C @ x[k - h2] + v[k]
        coloured = sum(
            (np.linalg.matrix_power(A, k - 1 - j) @ w[j] for j in range(k - h2, k)), np.zeros(n)
        )
        # (4)-(5): y~(k) = C_bar z(k) + v(k) - C_bar sum_{j=k-h2}^{k-1} A^(k-1-j) w(j).
        want = tr.C_bar @ z[k] + v[k] - tr.C_bar @ coloured
        assert np.allclose(tr.y_tilde(y, past(k)), want, atol=1e-9 * scale)


def test_agent_core_records_a_z_that_follows_the_delay_free_model(scenario_dir) -> None:
    sc = load_scenario(scenario_dir / "formation-wedge.toml").with_overrides(steps=40)
    core = AgentCore(sc, 2)
    recs = []
    for _ in range(40):
        core.sense()
        recs.append(core.act())
        core.advance()
    dyn, tr = sc.dynamics, core.transform
    for k in range(39):
        u_del = recs[k - dyn.h1].u if k >= dyn.h1 else np.zeros(dyn.m)
        w = recs[k + 1].x - dyn.A @ recs[k].x - dyn.B @ u_del  # the noise the plant drew
        assert np.allclose(recs[k + 1].z, dyn.A @ recs[k].z + tr.B_bar @ recs[k].u + w, atol=1e-12)


@pytest.mark.parametrize("h1", [0, 1, 3])
@pytest.mark.parametrize("h2", [0, 1, 3])
def test_input_sums_are_input_sum_of_h1_and_of_h_bit_for_bit(h1: int, h2: int) -> None:
    """The one-pass sums of (3) and (4) against input_sum, signed zeros included."""
    rng = np.random.default_rng(10 * h1 + h2)
    tr = DelayFreeTransform(_random_dynamics(rng, 3, 2, 2, h1, h2))
    for _ in range(20):
        past = [rng.normal(size=2) * rng.choice([1.0, 0.0, -0.0]) for _ in range(max(h1 + h2, 1))]
        first, total = tr.input_sums(past)
        assert first.tobytes() == tr.input_sum(past, h1).tobytes()
        assert total.tobytes() == tr.input_sum(past, h1 + h2).tobytes()
