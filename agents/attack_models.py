"""The fault models beyond Bernoulli, vectorised over R runs and U units (receivers or links).

Each model advances once per step from its own uniforms, [run, unit, width], drawn whatever
happens (a model switched off or outside [start, stop) still draws), so that live commands and
windows never shift a random stream (testudo.agents.noise tags MARKOV, BUDGET, DELAY).

- :class:`GilbertElliott`: the packet of step k is lost with loss_good or loss_bad in the
  chain's state s(k) (first uniform); then s(k+1) follows p (good -> bad) or r (bad -> good)
  (second uniform). s(0) is good.
- :class:`BudgetAttack`: the discrete De Persis-Tesi budget. With
  D(k) = max over s <= k of (attacked steps in [s, k) - (k - s)/T), the recursion
  D(k+1) = max(0, D(k) + a(k) - 1/T) holds, and every window ending at k+1 keeps
  attacked <= kappa + length/T iff D(k) + a(k) - 1/T <= kappa. The onsets' budget is the same
  with eta and tau_D. So the check at each step is exact over all windows.
- :class:`DelayDraw`: tau per packet: fixed, uniform on 0..max, or geometric with the mean
  (P(tau >= t) = q^t, q = mean / (1 + mean)), capped at max_steps.
"""

from __future__ import annotations

import numpy as np

from testudo.model.attack_config import BudgetDoS, DelayModel, FaultModel, MarkovLoss

_EPS = 1e-9  # budgets are sums of 1/T: let rounding not cost an allowed step


def burst_bounded(want: np.ndarray, burst: np.ndarray, d: int) -> tuple[np.ndarray, np.ndarray]:
    """The paper's burst bound: an attack wanted at a unit is done only while fewer than d
    steps in a row were attacked there; returns (done, the runs advanced). The Bernoulli DoS
    (testudo.agents.dos) and the plug-in attackers (testudo.agents.plugin_attack) both go
    through it."""
    hit = want & (burst < d)
    return hit, np.where(hit, burst + 1, 0)


class GilbertElliott:
    """A Gilbert-Elliott loss chain per (run, unit): two uniforms a step (the loss, then the
    transition), drawn whatever happens.

    Args:
        cfg: the model's frozen config (testudo.model.attack_config.MarkovLoss).
        runs: Monte Carlo runs.
        units: receivers or links, by the model's scope.
    """

    width = 2

    def __init__(self, cfg: MarkovLoss, runs: int, units: int) -> None:
        self.cfg = cfg
        self.bad = np.zeros((runs, units), dtype=bool)

    def step(self, u: np.ndarray, on: np.ndarray) -> np.ndarray:
        """[run, unit] bool: lost at this step (where `on`); the chains move on regardless."""
        c = self.cfg
        lost = u[..., 0] < np.where(self.bad, c.loss_bad, c.loss_good)
        self.bad = np.where(self.bad, u[..., 1] >= c.r, u[..., 1] < c.p)
        return lost & on


class BudgetAttack:
    """A budget-constrained DoS per (run, unit): at most kappa + D/T attacked steps over D and
    eta + D/tau_D onsets; one uniform a step (the "random" strategy's draw).

    Args:
        cfg: the model's frozen config (testudo.model.attack_config.BudgetDoS).
        runs: Monte Carlo runs.
        units: receivers or links, by the model's scope.
    """

    width = 1

    def __init__(self, cfg: BudgetDoS, runs: int, units: int) -> None:
        self.cfg = cfg
        self.duration = np.zeros((runs, units))  # D(k) of the attacked steps
        self.onsets = np.zeros((runs, units))  # the same for the onsets
        self.prev = np.zeros((runs, units), dtype=bool)

    def step(self, u: np.ndarray, on: np.ndarray) -> np.ndarray:
        """[run, unit] bool: the attacked units of this step, within both budgets.

        Args:
            u: [run, unit, 1] this step's uniforms.
            on: [run, unit] bool: where the model is on at this step.
        """
        c = self.cfg
        want = on if c.strategy == "greedy" else on & (u[..., 0] < c.probability)
        room = self.duration + 1.0 - 1.0 / c.T <= c.kappa + _EPS
        per_step = 1.0 / c.tau_D  # 0 when tau_D is inf: the onsets' budget never refills
        fresh = self.onsets + 1.0 - per_step <= c.eta + _EPS  # always when eta is inf
        hit = want & room & (self.prev | fresh)
        self.duration = np.maximum(0.0, self.duration + hit - 1.0 / c.T)
        self.onsets = np.maximum(0.0, self.onsets + (hit & ~self.prev) - per_step)
        self.prev = hit
        return hit


class DelayDraw:
    """A delay model's draw per (run, edge): one uniform a step, turned into a delay tau.

    Args:
        cfg: the model's frozen config (testudo.model.attack_config.DelayModel).
        runs: Monte Carlo runs.
        units: the edges.
    """

    width = 1

    def __init__(self, cfg: DelayModel, runs: int, units: int) -> None:
        self.cfg = cfg

    def step(self, u: np.ndarray, on: np.ndarray) -> np.ndarray:
        """[run, unit] int: each packet's delay tau (0 where not `on`)."""
        c = self.cfg
        if c.distribution == "fixed":
            tau = np.full(u.shape[:-1], c.steps, dtype=np.int64)
        elif c.distribution == "uniform":
            tau = np.minimum((u[..., 0] * (c.max_steps + 1)).astype(np.int64), c.max_steps)
        else:
            q = c.mean / (1.0 + c.mean)
            if q == 0.0:
                tau = np.zeros(u.shape[:-1], dtype=np.int64)
            else:
                # P(tau >= t) = q^t: tau = floor(log(1 - u) / log q)
                t = np.floor(np.log1p(-u[..., 0]) / np.log(q))
                tau = np.minimum(t, c.max_steps).astype(np.int64)
        return np.where(on, tau, 0)


def process_of(cfg: FaultModel, runs: int, units: int) -> GilbertElliott | BudgetAttack | DelayDraw:
    """The vectorised process of one configured model."""
    kind = {MarkovLoss: GilbertElliott, BudgetDoS: BudgetAttack, DelayModel: DelayDraw}[type(cfg)]
    return kind(cfg, runs, units)  # type: ignore[abstract]
