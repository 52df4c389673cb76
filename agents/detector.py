"""The receiver's chi-square test of each packet against its own prediction (7).

Receiver i keeps, per in-neighbour j, the last packet it accepted: x^_j(s|s) and u_prev. A
packet x^_j(k|k) of age a = k - s is tested against the prediction by (7) of that packet,
the reference's u_prev as the input plan and, for the last step, u_j(k-1) that the new
packet carries:

    x*_j(k) = A (A^(a-1) x^_j(s|s) + sum_{p<a-1} A^p B_bar u_prev) + B_bar u_j(k-1),
    r = x^_j(k|k) - x*_j(k).

Between packets the sender's estimate moves by B_bar u_j plus its filter's correction
K nu(k) (6), with the innovation covariance S = C_bar P C_bar^T + R in steady state (P from
the Riccati equation of the transformed system (5)). At age 1 the input is known and r is
exactly K nu(k): Sigma_1 = K S K^T. Over a steps

    Sigma_a = sum_{p<a} A^p K S K^T (A^p)^T,        g = r^T M_a r ~ chi2(dof_a),

where M_a projects out the directions A^p B_bar (p = 1..a-1) of the inputs the receiver does
not know (u_j(s), ..., u_j(k-2)). Measured before that projection on paper-example-1-designed
(false_alarm 0.05): age-2 packets were rejected at 0.77 and a receiver, once it had rejected
one, rejected every later packet (the age grows, the unknown inputs with it): the test locked
its receiver out for good.

The packet is rejected when g exceeds the chi-square quantile at 1 - false_alarm with the
projected residual's rank dof_a as degrees of freedom, and then treated as not delivered:
predicted by (7), as under DoS. The first packet of a sender, and one with dof_a = 0 (for
n = 2, m = 1: from age 3 on), are accepted untested (nothing left to test them with).
The nominal false-alarm rate is only as good as that model: the coloured noise of the output
delay makes the filter overconfident, and the sender's input differs from u_prev, so
`testudo check` measures the true rate (docs/attacks.md).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from testudo.agents.theory import SCHUR_MARGIN, spectral_radius
from testudo.agents.transform import DelayFreeTransform
from testudo.model.errors import ScenarioError
from testudo.model.messages import Packet, Verdict, vector
from testudo.model.scenario import Scenario

_RANK_TOL = 1e-9


@dataclasses.dataclass(frozen=True, eq=False)
class Test:
    """The test of a packet of one age: g = r^T M r against `threshold`, `dof` degrees of
    freedom (0: nothing left to test), Sigma_a the residual's covariance (before projection)."""

    cov: np.ndarray
    M: np.ndarray
    dof: int
    threshold: float | None


@dataclasses.dataclass(frozen=True, eq=False)
class ResidualModel:
    """The residual's covariance and test per age a, from the steady state of (6).

    Attributes:
        step_cov: K S K^T, the spread of one filter correction.
        S: the innovation covariance C_bar P C_bar^T + R the filter assumes.
    """

    A: np.ndarray
    B_bar: np.ndarray
    K: np.ndarray
    S: np.ndarray
    false_alarm: float
    thresholds: tuple[float, ...]  # the chi-square quantile at 1 - false_alarm per dof 0..n

    @classmethod
    def of(cls, scenario: Scenario) -> ResidualModel:
        # SciPy only with a detector on: an agent process without one never loads it
        # all of it at construction, before the run: a first import mid-run stalled an agent
        # past the proxy's step timeout
        """The steady-state residual model of the scenario's chi-square detector.

        Args:
            scenario: a scenario with a [protocol] detector and a steady-state Kalman filter.
        """
        import scipy.linalg as sl
        from scipy.stats import chi2

        dyn = scenario.dynamics
        tr = DelayFreeTransform(dyn)
        A, C, Q, R = np.asarray(dyn.A), tr.C_bar, np.asarray(dyn.Q), np.asarray(dyn.R)
        try:
            P = sl.solve_discrete_are(A.T, C.T, Q, R)  # P(k|k-1) in steady state
            S = C @ P @ C.T + R
            K = np.linalg.solve(S, C @ P).T
            # scipy may return a solution that does not stabilise (A = 1, C = 1, Q = 0: P = 0)
            stable = spectral_radius(A @ (np.eye(A.shape[0]) - K @ C)) < 1 - SCHUR_MARGIN
        except (np.linalg.LinAlgError, ValueError):
            stable = False
        if not stable:
            raise ScenarioError(
                f"{scenario.path}: protocol.detector: the chi-square test needs the "
                "steady-state Kalman filter (6), and its Riccati equation has no stabilising "
                "solution here: (A, C_bar) is not detectable, or Q leaves a mode on the unit "
                "circle unexcited"
            )
        fa = scenario.detector.false_alarm
        thresholds = tuple(float(chi2.ppf(1.0 - fa, d)) for d in range(dyn.n + 1))
        return cls(A, tr.B_bar, K, S, fa, thresholds)

    @property
    def step_cov(self) -> np.ndarray:
        """[n, n] K S K^T: the covariance the innovation adds to the estimate in one step."""
        return self.K @ self.S @ self.K.T

    @functools.lru_cache(maxsize=1024)  # noqa: B019 - one model per receiver
    def at(self, age: int, unknown: tuple[int, ...] = ()) -> Test:
        """The test of a packet `age` >= 1 steps newer than the reference.

        Sigma_a = sum_{p<a} A^p K S K^T (A^p)^T. `unknown`: the p >= 1 for which the input
        u_j(k-1-p) is unknown (its packet was not delivered); their directions A^p B_bar are
        projected out (the likelihood-ratio test with unknown inputs), which leaves
        dof = rank(Sigma_a) - rank of those directions."""
        step = self.step_cov
        cov = np.zeros_like(step)
        Ap = np.eye(self.A.shape[0])
        dirs = []
        for p in range(age):
            cov = cov + Ap @ step @ Ap.T
            if p in unknown:
                dirs.append(Ap @ self.B_bar)
            Ap = self.A @ Ap
        pinv = np.linalg.pinv(cov, rcond=_RANK_TOL, hermitian=True)
        rank = _rank(cov)
        M = pinv
        if dirs:
            Bu = np.hstack(dirs)
            G = Bu.T @ pinv @ Bu
            M = pinv - pinv @ Bu @ np.linalg.pinv(G, rcond=_RANK_TOL, hermitian=True) @ Bu.T @ pinv
            rank -= _rank(G)
        rank = max(rank, 0)
        threshold = self.thresholds[rank] if rank else None
        return Test(cov, M, rank, threshold)

    def residual(self, ref: Packet, pkt: Packet, inputs: dict[int, np.ndarray]) -> np.ndarray:
        """r = x^_j(k|k) minus (7) of the reference over the age, with the sender's input
        u_j(t) where a delivered packet told it (`inputs`), else the reference's u_prev."""
        x = vector(ref.x_hat)
        plan = vector(ref.u_prev)
        for t in range(ref.step, pkt.step):
            x = self.A @ x + self.B_bar @ inputs.get(t, plan)
        return vector(pkt.x_hat) - x


def _rank(M: np.ndarray) -> int:
    vals = np.linalg.eigvalsh((M + M.T) / 2)
    top = max(float(vals.max(initial=0.0)), 1e-300)
    return int((vals > _RANK_TOL * top).sum())


class Chi2Detector:
    """One receiver's test of every packet it would use (the newest of each sender)."""

    def __init__(self, model: ResidualModel, leader_input: np.ndarray | None = None) -> None:
        self.model = model
        self._u0 = leader_input  # the leader applies u_0 at every step: its inputs are known
        self._accepted: dict[int, Packet] = {}
        self._inputs: dict[int, dict[int, np.ndarray]] = {}  # sender -> step t -> u_j(t)

    def test(self, pkt: Packet) -> Verdict:
        """The verdict on `pkt`; an accepted packet becomes the sender's reference. A packet
        with nothing left to test (the first, or one whose unknown inputs explain any
        residual) is accepted untested (statistic None)."""
        j, k = pkt.sender, pkt.step
        inputs = self._inputs.setdefault(j, {})
        inputs[k - 1] = vector(pkt.u_prev)  # u_prev is the sender's u_j(k-1), kept as sent
        ref = self._accepted.get(j)
        if ref is None:
            return self._accept(pkt, Verdict(j, k, 0, None, None, True, 0))
        age = k - ref.step
        if j == 0 and self._u0 is not None:
            for t in range(max(ref.step, 0), k):
                inputs.setdefault(t, self._u0)
        unknown = tuple(k - 1 - t for t in range(ref.step, k) if t not in inputs)
        test = self.model.at(age, unknown)
        if test.threshold is None:
            return self._accept(pkt, Verdict(j, k, age, None, None, True, 0))
        r = self.model.residual(ref, pkt, inputs)
        g = float(r @ test.M @ r)
        verdict = Verdict(j, k, age, g, test.threshold, bool(g <= test.threshold), test.dof)
        # NaN (a diverged sender) is rejected
        return self._accept(pkt, verdict) if verdict.accepted else verdict

    def _accept(self, pkt: Packet, verdict: Verdict) -> Verdict:
        self._accepted[pkt.sender] = pkt
        inputs = self._inputs[pkt.sender]
        for t in [t for t in inputs if t < pkt.step]:
            del inputs[t]
        return verdict
