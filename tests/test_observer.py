"""The observer (6) against an independent filterpy KalmanFilter per agent, bit for bit: the
shared covariance steps (agents/observer.py) change no digit of any estimate."""

from __future__ import annotations

import numpy as np
import pytest

from testudo.agents import observer as obs_mod
from testudo.agents.observer import Covariances, KalmanFilter, Observer, covariances
from testudo.agents.transform import DelayFreeTransform
from testudo.model.scenario import load_scenario, shipped_dir


def _plain(dyn, B_bar, C_bar, x0) -> KalmanFilter:
    kf = KalmanFilter(dim_x=dyn.n, dim_z=dyn.l, dim_u=dyn.m)
    kf.F, kf.B, kf.H = np.array(dyn.A), np.array(B_bar), np.array(C_bar)
    kf.Q, kf.R, kf.P = np.array(dyn.Q), np.array(dyn.R), np.array(dyn.P0)
    kf.x = np.array(x0, dtype=float).reshape(-1, 1)
    return kf


@pytest.mark.parametrize("name", ["formation-wedge.toml", "paper-example-2.toml"])
def test_observers_sharing_covariances_equal_a_filterpy_filter_each(name, monkeypatch):
    monkeypatch.setattr(obs_mod, "_MODELS", {})  # this test's steps only (earlier tests share)
    dyn = load_scenario(shipped_dir() / name).dynamics
    tr = DelayFreeTransform(dyn)
    rng = np.random.default_rng(7)
    x0s = rng.normal(size=(3, dyn.n))
    ours = [Observer(dyn, tr.B_bar, tr.C_bar, x0) for x0 in x0s]
    theirs = [_plain(dyn, tr.B_bar, tr.C_bar, x0) for x0 in x0s]
    late = None  # a restarted agent: a fresh filter from P0 halfway
    for k in range(300):
        if k == 150:
            late = (
                Observer(dyn, tr.B_bar, tr.C_bar, x0s[0]),
                _plain(dyn, tr.B_bar, tr.C_bar, x0s[0]),
            )
        pairs = list(zip(ours, theirs, strict=True)) + ([late] if late else [])
        for o, kf in pairs:
            if k % 7:  # some steps without a measurement (k < h2 in AgentCore)
                y = rng.normal(size=dyn.l)
                o.update(y)
                kf.update(y.reshape(-1, 1))
            u = rng.normal(size=dyn.m)
            o.predict(u)
            kf.predict(u=u.reshape(-1, 1))
            assert np.array_equal(o.x_hat, kf.x[:, 0])
            assert np.array_equal(o.P, kf.P) and np.array_equal(o.K, kf.K)
    # one covariance model for all, and P settled in its last bit: few distinct steps kept
    cov = covariances(np.array(dyn.A, dtype=float), np.array(tr.C_bar, dtype=float),
                      np.array(dyn.Q, dtype=float), np.array(dyn.R, dtype=float))  # fmt: skip
    assert all(o._cov is cov for o in ours)
    assert len(cov._predict) < 300


def test_a_filter_that_never_settles_recomputes_instead_of_growing(monkeypatch):
    monkeypatch.setattr(Covariances, "LIMIT", 5)
    F, H = np.array([[1.01]]), np.array([[1.0]])  # unstable and Q grows P: no fixed point
    cov = Covariances(F, H, np.array([[1.0]]), np.array([[1e-12]]))
    P = np.array([[1.0]])
    kf = KalmanFilter(dim_x=1, dim_z=1)
    kf.F, kf.H, kf.Q, kf.R, kf.P = F, H, np.array([[1.0]]), np.array([[1e-12]]), P.copy()
    for _ in range(40):
        P = cov.predict(P)
        kf.predict()
        assert np.array_equal(P, kf.P) and len(cov._predict) <= 5
    with pytest.raises(ValueError, match="read-only"):
        P[0, 0] = 0.0  # shared between observers: nobody may write into it


def test_models_beyond_the_bound_drop_the_oldest_not_their_observers(monkeypatch):
    monkeypatch.setattr(obs_mod, "_MODELS", {})
    monkeypatch.setattr(obs_mod, "MAX_MODELS", 3)
    H, R = np.array([[1.0]]), np.array([[1.0]])
    made = [covariances(np.array([[0.5]]), H, np.array([[q]]), R) for q in (1.0, 2.0, 3.0, 4.0)]
    assert len(obs_mod._MODELS) == 3 and made[0] not in obs_mod._MODELS.values()
    assert covariances(np.array([[0.5]]), H, np.array([[4.0]]), R) is made[3]  # shared
    P = made[0].predict(np.array([[1.0]]))  # a dropped model still works for its observers
    assert P[0, 0] == 0.5 * 1.0 * 0.5 + 1.0
