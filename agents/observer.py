"""The Kalman observer, eq. (6), on the transformed system (A, B_bar, C_bar, Q, R).

    predict:  x^(k+1|k) = A x^(k|k) + B_bar u(k),   P(k+1|k) = A P(k|k) A^T + Q
    update:   K = P(k|k-1) C_bar^T (C_bar P(k|k-1) C_bar^T + R)^-1
              x^(k|k) = x^(k|k-1) + K (y~(k) - C_bar x^(k|k-1)),  P(k|k) = P(k|k-1) - K C_bar P

filterpy's KalmanFilter does the arithmetic. As the paper does, the filter uses R as given,
although the transformed measurement noise is coloured (see docs/paper-reading in README).
"""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import numpy as np

from testudo.scenario import Dynamics


def _logpdf(*args, **kwargs):
    """filterpy.stats.logpdf on first use (only the filter's log-likelihood needs it)."""
    from filterpy.stats import logpdf

    return logpdf(*args, **kwargs)


def _kalman_filter_class() -> type:
    """filterpy.kalman.kalman_filter.KalmanFilter, loaded without filterpy's package __init__.

    Those import all of filterpy and scipy.stats (0.8-1.5 s per process, issue 12), while
    kalman_filter.py needs numpy, filterpy.common.helpers and, lazily, logpdf. The stand-in
    parents are removed again, so a later `import filterpy` runs the real package (which then
    reuses this module object).
    """
    name = "filterpy.kalman.kalman_filter"
    if name in sys.modules:
        return sys.modules[name].KalmanFilter
    root = Path(importlib.util.find_spec("filterpy").submodule_search_locations[0])
    saved = {k: sys.modules.get(k) for k in ("filterpy", "filterpy.kalman", "filterpy.common",
                                             "filterpy.stats")}  # fmt: skip
    try:
        for k in saved:
            sys.modules[k] = mod = types.ModuleType(k)
            mod.__path__ = [str(root.joinpath(*k.split(".")[1:]))]
        helpers = _load("filterpy.common.helpers", root / "common" / "helpers.py")
        sys.modules["filterpy.common"].__dict__.update(
            pretty_str=helpers.pretty_str, reshape_z=helpers.reshape_z
        )
        sys.modules["filterpy.stats"].logpdf = _logpdf
        module = _load(name, root / "kalman" / "kalman_filter.py")
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    return module.KalmanFilter


def _load(name: str, path: Path) -> types.ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


KalmanFilter = _kalman_filter_class()


class Observer:
    """One agent's estimate x^_i(k|k) of its delay-free state z_i(k)."""

    def __init__(
        self, dynamics: Dynamics, B_bar: np.ndarray, C_bar: np.ndarray, x0: np.ndarray
    ) -> None:
        n, m, l = dynamics.n, dynamics.m, dynamics.l
        kf = KalmanFilter(dim_x=n, dim_z=l, dim_u=m)
        kf.F = np.array(dynamics.A)
        kf.B = np.array(B_bar)
        kf.H = np.array(C_bar)
        kf.Q = np.array(dynamics.Q)
        kf.R = np.array(dynamics.R)
        kf.P = np.array(dynamics.P0)  # P(0|-1): the paper's P_i(0|0) used as the first prior
        kf.x = np.array(x0, dtype=float).reshape(n, 1)  # z(0) = x(0) (5)
        self._kf = kf

    @property
    def x_hat(self) -> np.ndarray:
        return self._kf.x[:, 0].copy()

    @property
    def P(self) -> np.ndarray:
        return self._kf.P.copy()

    @property
    def K(self) -> np.ndarray:
        """The gain of the last update."""
        return self._kf.K.copy()

    def update(self, y_tilde: np.ndarray) -> None:
        self._kf.update(np.asarray(y_tilde, dtype=float).reshape(-1, 1))

    def predict(self, u: np.ndarray) -> None:
        self._kf.predict(u=np.asarray(u, dtype=float).reshape(-1, 1))

    def shift(self, d: np.ndarray) -> None:
        """Move the estimate by -d (the leader frame's common disturbance)."""
        self._kf.x = self._kf.x - np.asarray(d, dtype=float).reshape(-1, 1)
