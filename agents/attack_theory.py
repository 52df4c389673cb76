"""What the theory says of the fault models (markov, budget and delay tables of [attack]).

- Closed forms per model (:func:`model_rates`): the Gilbert-Elliott stationary loss
  (r loss_good + p loss_bad) / (p + r) and mean burst 1/r; the budget's long-run bound min(1, 1/T)
  on the share of attacked steps; a delay's mean and maximum.
- The mean-square growth of the attacked loop, in the error coordinates of
  testudo.agents.jump_growth (noise-free, perfect estimates, "predict" compensation):
  - exact (:func:`exact_growth`) when every attack is a chain per receiver: the Bernoulli run
    length and the Gilbert-Elliott chains (its loss draw folded into the state), combined per
    receiver; the growth is the spectral radius of the Markov jump linear system's
    second-moment map;
  - otherwise by a seeded Monte Carlo of that same error system driven by the attack process
    itself (:func:`attacked_growth`), which covers link scope, windows, the budget model (whose
    greedy strategy is the worst case the bound allows, `greedy=True`) and delays: a packet of
    age a enters as A^a e_j(k - a), the predictor's (7) over its age.

Both return the per-step factor of the RMS consensus error (sqrt of the mean-square growth).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from testudo.agents import theory
from testudo.agents.attack_streams import model_units, model_widths
from testudo.agents.chains import follower_groups
from testudo.agents.delivery import DelayLine, Links
from testudo.agents.dos import AttackProcess, effective_attack_rate
from testudo.agents.jump_growth import chain_jump_system, group_growth, receiver_chains
from testudo.agents.measures import finite_or_none
from testudo.agents.noise import Stream, stream
from testudo.agents.transform import DelayFreeTransform
from testudo.model.attack_config import BudgetDoS, DelayModel, MarkovLoss
from testudo.model.scenario import AttackConfig, Scenario


def model_rates(scenario: Scenario) -> list[dict]:
    """The closed forms of every fault model of the scenario, for `check`."""
    out = []
    for m in scenario.attack.models:
        reach = {"scope": m.reach.scope, "start": m.reach.start, "stop": m.reach.stop}
        if isinstance(m, MarkovLoss):
            out.append({"name": m.name, "kind": "markov", **reach, "p": m.p, "r": m.r,
                        "loss_good": m.loss_good, "loss_bad": m.loss_bad,
                        "bad_share": m.bad_share, "loss_rate": m.loss_rate,
                        "mean_burst": m.mean_burst})  # fmt: skip
        elif isinstance(m, BudgetDoS):
            out.append({"name": m.name, "kind": "budget", **reach, "kappa": m.kappa, "T": m.T,
                        "eta": finite_or_none(m.eta), "tau_D": finite_or_none(m.tau_D),
                        "strategy": m.strategy, "rate_bound": m.rate_bound})  # fmt: skip
        else:
            out.append({"name": m.name, "kind": "delay", **reach,
                        "distribution": m.distribution, "mean_delay": delay_mean(m),
                        "max_delay": m.max_delay})  # fmt: skip
    return out


def rate_lines(scenario: Scenario) -> list[str]:
    """One line per fault model with its closed forms, for `check`'s text output."""
    lines = []
    for r in model_rates(scenario):
        if r["kind"] == "markov":
            burst = "" if r["mean_burst"] is None else f", mean burst 1/r = {r['mean_burst']:.4g}"
            lines.append(f"{r['name']} (Gilbert-Elliott p = {r['p']:.4g}, r = {r['r']:.4g}): "
                         f"stationary loss {r['loss_rate']:.4g}{burst}")  # fmt: skip
        elif r["kind"] == "budget":
            lines.append(f"{r['name']} (budget kappa = {r['kappa']:g}, T = {r['T']:g}, "
                         f"{r['strategy']}): attacked share <= min(1, 1/T) = "
                         f"{r['rate_bound']:.4g} in the long run")  # fmt: skip
        else:
            lines.append(f"{r['name']} ({r['distribution']} delay): mean "
                         f"{r['mean_delay']:.4g} steps, at most {r['max_delay']}; it enters "
                         "through the predictor's age (7)")  # fmt: skip
    return lines


def delay_mean(m: DelayModel) -> float:
    """E[tau]: fixed steps, max/2 for uniform, and the capped geometric's mean."""
    if m.distribution == "fixed":
        return float(m.steps)
    if m.distribution == "uniform":
        return m.max_steps / 2
    q = m.mean / (1 + m.mean)
    return float(sum(q**t for t in range(1, m.max_steps + 1)))  # sum of P(tau >= t)


def exact_growth(scenario: Scenario) -> float | None:
    """Per-step RMS growth of the attacked loop, exact (Markov jump linear system), or None."""
    chains = receiver_chains(scenario)
    if chains is None:
        return None
    A, BG, adj, b = _loop(scenario)
    rho = max(group_growth(chain_jump_system(A, BG, adj, b, g, chains))
              for g in follower_groups(adj))  # fmt: skip
    return float(np.sqrt(rho))


def _loop(scenario: Scenario):
    dyn = scenario.dynamics
    B_bar = DelayFreeTransform(dyn).B_bar
    BG = [B_bar @ np.array(a.gain) for a in scenario.agents[1:]]
    return np.array(dyn.A), BG, scenario.adjacency, scenario.leader_weights


def attacked_growth(
    scenario: Scenario, *, paths: int = 400, steps: int = 300, seed: int = 0, greedy: bool = False
) -> float | None:
    """Per-step RMS growth of the attacked loop under every attack of the scenario, by a seeded
    noise-free Monte Carlo (None unless "predict" compensation). `greedy`: budget models
    attack whenever their budgets allow (the worst case)."""
    if scenario.compensation != "predict":
        return None
    sc = scenario.with_overrides(steps=steps)
    if greedy and sc.attack.budget:
        budget = tuple(dataclasses.replace(m, strategy="greedy") for m in sc.attack.budget)
        sc = dataclasses.replace(sc, attack=dataclasses.replace(sc.attack, budget=budget))
    A, BG_list, _, _ = _loop(sc)
    n, N = A.shape[0], sc.n_followers
    BG = np.stack(BG_list)
    links = Links.of(sc)
    E = len(links)
    snd, rcv = links.sender, links.receiver
    into = np.zeros((E, N + 1))
    into[np.arange(E), rcv] = links.weight  # drive_i = sum_e w_e p_e - (g_i + b_i) e_i
    total = into.sum(axis=0)[1:]
    proc = AttackProcess(sc, runs=paths)
    chains = len(sc.agents) - 1 if sc.attack.scope == "receiver" else E
    units = [len(model_units(sc, m)) for m in sc.attack.models]
    widths = model_widths(sc)
    rng = stream(Stream.GROWTH, seed, 1)
    e = rng.standard_normal((paths, N + 1, n))
    e[:, 0] = 0.0  # the leader's own error is zero
    p = e[:, snd].copy()
    late = DelayLine(sc.attack.max_delay, paths, E, n, 1) if proc.has_delay else None
    zero_u, zero_drive = np.zeros((paths, E, 1)), np.zeros(n)
    log_scale, half = 0.0, 0.0
    for k in range(steps):
        u = rng.random((paths, chains))
        extra = [rng.random((paths, c, w)) for c, w in zip(units, widths, strict=True)]
        att = proc.step(k, u, extra)
        prop = p @ A.T  # (7): the leader's input drive cancels in error coordinates
        if late is None:
            p = np.where(att.drop[..., None], prop, e[:, snd])
        else:
            assert att.tau is not None
            late.send(k, att.tau, e[:, snd], zero_u)
            got, fresh, _, _ = late.arrive(
                k, att.drop, A.T, np.zeros((1, n)), zero_drive, "predict"
            )
            p = np.where(got[..., None], fresh, prop)
        drive = np.einsum("ei,pen->pin", into, p)[:, 1:] - total[None, :, None] * e[:, 1:]
        e = e.copy()
        e[:, 1:] = e[:, 1:] @ A.T + np.einsum("imn,pin->pim", BG, drive)
        ms = float(np.mean(np.sum(e**2, axis=(1, 2))))
        if not np.isfinite(ms) or ms == 0.0:
            return float("inf") if not np.isfinite(ms) else 0.0
        scale = np.sqrt(ms)
        e, p = e / scale, p / scale  # renormalise; the log keeps the scale
        if late is not None:
            late.x /= scale
        log_scale += np.log(ms)
        if k == steps // 2 - 1:
            half = log_scale
    return float(np.exp((log_scale - half) / (steps - steps // 2) / 2))


@dataclasses.dataclass(frozen=True)
class NetworkCheck:
    """Theorem 1 and the attack figures with the loss a network really gave (`check --run`).

    Attributes:
        loss_rate: the measured share of lost packets (attack plus late), standing in for alpha.
        longest_burst: the longest run of consecutive lost steps, standing in for d.
        burst_bound: the file's d (attack.max_burst), which Theorem 1 assumes.
        bound_exceeded: longest_burst > burst_bound.
        schur: Theorem 1 holds for that Bernoulli DoS.
        attack_rate_effective: the effective attack rate with the measured loss and burst.
        attack_rate_effective_file: the same with the file's alpha and d.
        attack_ms_growth: the RMS consensus error's factor per step under that DoS (a seeded
            noise-free Monte Carlo; None without loss).
    """

    loss_rate: float
    longest_burst: int
    burst_bound: int
    bound_exceeded: bool
    schur: bool
    attack_rate_effective: float
    attack_rate_effective_file: float
    attack_ms_growth: float | None

    def to_json(self) -> dict[str, float | int | bool | None]:
        """The check as plain JSON values, keys in field order."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(NetworkCheck)}


def network_check(scenario: Scenario, loss_rate: float, longest_burst: int) -> NetworkCheck:
    """Theorem 1 and the attack figures with the loss the network really gave (check --run).

    The measured loss rate and longest burst (analysis/timing.py: attack plus late, the worst
    receiver) stand in for the file's Bernoulli alpha and d, as a receiver-scope Bernoulli
    DoS on every follower with runs capped at that burst: an i.i.d. model of a loss that may
    have been correlated, so the growth is an estimate, not a bound.
    """
    followers = tuple(a.id for a in scenario.agents[1:])
    alpha = min(max(loss_rate, 0.0), 1.0)
    att = AttackConfig(alpha, int(longest_burst), "receiver", followers, (), ())
    sc = dataclasses.replace(scenario, attack=att)
    res = theory.check_theorem1(sc)
    d = scenario.attack.max_burst
    return NetworkCheck(
        loss_rate=loss_rate,
        longest_burst=int(longest_burst),
        burst_bound=d,
        bound_exceeded=int(longest_burst) > d,
        schur=res.schur,
        attack_rate_effective=effective_attack_rate(alpha, int(longest_burst)),
        attack_rate_effective_file=effective_attack_rate(scenario.attack.probability, d),
        attack_ms_growth=theory.attacked_growth(sc) if alpha > 0 else None,
    )
