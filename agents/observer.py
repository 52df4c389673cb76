"""The Kalman observer, eq. (6), on the transformed system (A, B_bar, C_bar, Q, R).

    predict:  x^(k+1|k) = A x^(k|k) + B_bar u(k),   P(k+1|k) = A P(k|k) A^T + Q
    update:   K = P(k|k-1) C_bar^T (C_bar P(k|k-1) C_bar^T + R)^-1
              x^(k|k) = x^(k|k-1) + K (y~(k) - C_bar x^(k|k-1)),  P(k|k) = P(k|k-1) - K C_bar P

filterpy's KalmanFilter does the covariance arithmetic (P, S, K of (6)); the estimate's two
lines, the same numpy calls as filterpy's, are done here. P, S and K do not depend on the data:
they are the same for every agent of a scenario, and after some steps P stops changing in its
last bit (formation-wedge: from step 134 on). :class:`Covariances` therefore computes each step
of P once per process, keyed by the bytes of P: packed agents share it, and a converged filter
costs two matrix products a step, not filterpy's whole update. Bit for bit what a
KalmanFilter of its own gives each agent (tests/test_observer.py).

As the paper does, the filter uses R as given, although the transformed measurement noise is
coloured (see docs/paper.md).
"""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import numpy as np

from testudo.model.scenario import Dynamics


def _logpdf(*args, **kwargs):
    """filterpy.stats.logpdf on first use (only the filter's log-likelihood needs it)."""
    from filterpy.stats import logpdf

    return logpdf(*args, **kwargs)


def _kalman_filter_class() -> type:
    """filterpy.kalman.kalman_filter.KalmanFilter, loaded without filterpy's package __init__.

    Those import all of filterpy and scipy.stats (0.8-1.5 s per process), while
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


class Covariances:
    """The covariance steps of one model (F, H, Q, R), each computed once by filterpy.

    `update(P)` -> (K, P(k|k)) from the prior P(k|k-1); `predict(P)` -> P(k+1|k). The results
    are read-only and shared; at most LIMIT are kept (a filter that never settles in its last
    bit recomputes, it does not grow the cache without bound).
    """

    LIMIT = 4096

    def __init__(self, F, H, Q, R) -> None:
        n, l = F.shape[0], H.shape[0]
        kf = KalmanFilter(dim_x=n, dim_z=l)
        kf.F, kf.H, kf.Q, kf.R = F, H, Q, R
        kf.B = None
        self._kf, self._zero = kf, np.zeros((l, 1))
        self._update: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        self._predict: dict[bytes, np.ndarray] = {}

    def update(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The measurement update of a covariance, cached by its bytes.

        Args:
            P: [n, n] the prior covariance.

        Returns:
            ([n, n] the posterior covariance, [n, p] the Kalman gain).
        """
        key = P.tobytes()
        got = self._update.get(key)
        if got is None:
            kf = self._kf
            kf.P, kf.x = P.copy(), np.zeros((P.shape[0], 1))  # P, S, K need no data
            kf.update(self._zero)
            got = (_frozen(kf.K), _frozen(kf.P))
            _keep(self._update, key, got)
        return got

    def predict(self, P: np.ndarray) -> np.ndarray:
        """The time update of a covariance, cached by its bytes.

        Args:
            P: [n, n] the posterior covariance.

        Returns:
            [n, n] the prior covariance of the next step.
        """
        key = P.tobytes()
        got = self._predict.get(key)
        if got is None:
            kf = self._kf
            kf.P, kf.x = P.copy(), np.zeros((P.shape[0], 1))
            kf.predict()
            got = _frozen(kf.P)
            _keep(self._predict, key, got)
        return got


def _frozen(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a.setflags(write=False)
    return a


def _keep(cache: dict, key: bytes, value) -> None:
    if len(cache) >= Covariances.LIMIT:
        cache.clear()
    cache[key] = value


_MODELS: dict[bytes, Covariances] = {}  # one per model in this process
MAX_MODELS = 16  # a sweep over noise makes a model per value: keep the newest few


def covariances(F, H, Q, R) -> Covariances:
    """The process's shared :class:`Covariances` of this model."""
    key = b"|".join(np.ascontiguousarray(a, dtype=float).tobytes() + str(a.shape).encode()
                    for a in (F, H, Q, R))  # fmt: skip
    if key not in _MODELS:
        if len(_MODELS) >= MAX_MODELS:
            _MODELS.pop(next(iter(_MODELS)))  # the oldest; its observers keep their own
        _MODELS[key] = Covariances(F, H, Q, R)
    return _MODELS[key]


class Observer:
    """One agent's estimate x^_i(k|k) of its delay-free state z_i(k)."""

    def __init__(
        self, dynamics: Dynamics, B_bar: np.ndarray, C_bar: np.ndarray, x0: np.ndarray
    ) -> None:
        n, l = dynamics.n, dynamics.l
        self._F = np.array(dynamics.A, dtype=float)
        self._B = np.array(B_bar, dtype=float)
        self._H = np.array(C_bar, dtype=float)
        Q, R = np.array(dynamics.Q, dtype=float), np.array(dynamics.R, dtype=float)
        self._cov = covariances(self._F, self._H, Q, R)
        self._P = _frozen(np.array(dynamics.P0, dtype=float))  # P(0|-1): the paper's P_i(0|0)
        self._K = np.zeros((n, l))  # as filterpy's before its first update
        self._x = np.array(x0, dtype=float).reshape(n, 1)  # z(0) = x(0) (5)

    @property
    def x_hat(self) -> np.ndarray:
        """[n] the current estimate x^ (a copy)."""
        return self._x[:, 0].copy()

    @property
    def P(self) -> np.ndarray:
        """[n, n] the current error covariance (a copy)."""
        return self._P.copy()

    @property
    def K(self) -> np.ndarray:
        """The gain of the last update."""
        return self._K.copy()

    def update(self, y_tilde: np.ndarray) -> None:
        """x^(k|k) = x^(k|k-1) + K (y~ - C_bar x^(k|k-1)), as filterpy's update computes it."""
        z = np.asarray(y_tilde, dtype=float).reshape(-1, 1)
        self._K, self._P = self._cov.update(self._P)
        self._x = self._x + np.dot(self._K, z - np.dot(self._H, self._x))

    def predict(self, u: np.ndarray) -> None:
        """x^(k+1|k) = A x^(k|k) + B_bar u(k), as filterpy's predict computes it."""
        u = np.asarray(u, dtype=float).reshape(-1, 1)
        self._x = np.dot(self._F, self._x) + np.dot(self._B, u)
        self._P = self._cov.predict(self._P)

    def shift(self, d: np.ndarray) -> None:
        """Move the estimate by -d (the leader frame's common disturbance)."""
        self._x = self._x - np.asarray(d, dtype=float).reshape(-1, 1)
