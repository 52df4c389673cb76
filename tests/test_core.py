"""The agent core: predictor (7)-(8)/(13), protocol (9), and seed determinism."""

from __future__ import annotations

import numpy as np
import pytest

from testudo.agents.core import AgentCore
from testudo.agents.measures import consensus_error, offsets_of
from testudo.agents.predictor import NeighbourPredictor
from testudo.agents.protocol import consensus_input
from testudo.agents.simulate import run_once
from testudo.model.errors import ControllerError
from testudo.model.scenario import load_scenario, parse_scenario


def _setup(rng: np.random.Generator):
    A = np.array([[1.2, 0.25], [-0.2, 1.0]])
    B_bar = rng.normal(size=(2, 1))
    u0 = np.array([0.8])
    return A, B_bar, u0


@pytest.mark.parametrize("gap", [1, 2, 5])
def test_predict_mode_matches_the_closed_form_13(gap: int) -> None:
    rng = np.random.default_rng(gap)
    A, B_bar, u0 = _setup(rng)
    pred = NeighbourPredictor(A, B_bar, u0, "predict")
    x_s = rng.normal(size=2)
    pred.receive(3, 10, x_s, np.array([0.1]))
    for k in range(11, 10 + gap):  # asked at every step of the blackout, as the protocol does
        pred.estimate(3, k)
    got = pred.estimate(3, 10 + gap)
    # (13): x^(k|k-d) = A^d x^(k-d|k-d) + sum_{tau=1}^{d} A^(d-tau) B_bar u0
    want = np.linalg.matrix_power(A, gap) @ x_s + sum(
        np.linalg.matrix_power(A, gap - t) @ B_bar @ u0 for t in range(1, gap + 1)
    )
    assert np.allclose(got, want, atol=1e-12)
    assert pred.staleness(3, 10 + gap) == gap


def test_hold_uses_the_senders_last_input_and_none_keeps_the_stale_estimate() -> None:
    rng = np.random.default_rng(7)
    A, B_bar, u0 = _setup(rng)
    x_s, u_last = rng.normal(size=2), np.array([-0.4])
    hold = NeighbourPredictor(A, B_bar, u0, "hold")
    none = NeighbourPredictor(A, B_bar, u0, "none")
    for p in (hold, none):
        p.receive(1, 0, x_s, u_last)
    assert np.allclose(hold.estimate(1, 1), A @ x_s + B_bar @ u_last)
    assert np.allclose(none.estimate(1, 1), x_s)
    assert hold.estimate(2, 1) is None  # never heard from: left out of (9)
    with pytest.raises(ValueError, match="unknown compensation mode 'magic'"):
        NeighbourPredictor(A, B_bar, u0, "magic")


def test_protocol_9_with_offsets_against_a_hand_computation() -> None:
    G = np.array([[-0.2, 0.4]])
    me, f_i = np.array([1.0, 2.0]), np.array([0.5, 0.0])
    nb = [
        (1.0, np.array([3.0, 1.0]), np.zeros(2)),
        (0.5, np.array([0.0, -1.0]), np.array([1.0, 1.0])),
    ]
    u = consensus_input(G, me, f_i, nb, np.array([0.8]))
    d = 1.0 * (np.array([3.0, 1.0]) - (me - f_i)) + 0.5 * (np.array([-1.0, -2.0]) - (me - f_i))
    assert np.allclose(u, G @ d + 0.8)


def test_one_seed_gives_identical_runs_and_another_seed_differs(scenario_dir) -> None:
    sc = load_scenario(scenario_dir / "formation-wedge.toml").with_overrides(steps=60)
    a, b = run_once(sc), run_once(sc)
    for field in ("x", "z", "x_hat", "u", "attacked"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    c = run_once(sc.with_overrides(seed=sc.run.seed + 1))
    assert not np.array_equal(a.x, c.x)
    assert not np.array_equal(a.attacked, c.attacked)


def test_consensus_error_is_the_mean_over_followers_of_the_squared_formation_error(
    scenario_dir,
) -> None:
    sc = load_scenario(scenario_dir / "formation-wedge.toml").with_overrides(steps=5)
    tr = run_once(sc)
    f = offsets_of(sc)
    k = 3
    want = np.mean([np.sum((tr.z[k, i] - tr.z[k, 0] - f[i]) ** 2) for i in range(1, 7)])
    assert consensus_error(tr.z, f)[k] == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("gain_scale", [1.0, 40.0])
def test_the_built_in_protocols_short_path_is_its_controller_path_bit_for_bit(
    scenario_dir, monkeypatch, gain_scale: float
) -> None:
    """AgentCore's (9) without the Observation against PaperProtocol through checked_control:
    on formation-wedge under attack the same numbers; on a copy whose gains overflow u from
    finite estimates, the same error (the short path hands a non-finite u back)."""

    g = "gain = [[3.9, 0.0, 5.0, 0.0], [0.0, 3.9, 0.0, 5.0]]"
    a, b = 3.9 * gain_scale, 5.0 * gain_scale
    text = (scenario_dir / "formation-wedge.toml").read_text()
    text = text.replace(g, f"gain = [[{a}, 0.0, {b}, 0.0], [0.0, {a}, 0.0, {b}]]")
    sc = parse_scenario(text, "wedge.toml").with_overrides(steps=400)

    def both():
        out = []
        for short in (True, False):
            if not short:
                monkeypatch.setattr(AgentCore, "_protocol_input", lambda self, k, lost: False)
            try:
                out.append(run_once(sc))
            except ControllerError as exc:
                out.append(str(exc))
        return out

    short, long = both()
    if gain_scale == 1.0:
        for name in ("x", "z", "x_hat", "u"):
            np.testing.assert_array_equal(getattr(short, name), getattr(long, name), name)
    else:
        assert short == long
        assert "control() returned a non-finite value [inf, inf] from finite" in short
