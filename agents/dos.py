"""The denial-of-service process: which receivers (or links) are attacked at each step.

Per receiver i and step k the paper's alpha_i(k) ~ Bernoulli(alpha), with at most d = max_burst
consecutive attacked steps: after d in a row the next step is not attacked. An attacked
receiver gets none of the packets addressed to it in that step. On top of that:

- scope "link": an independent Bernoulli chain per directed edge instead of per receiver;
- targets: which receivers the Bernoulli attack may hit;
- windows: explicit step ranges per receiver, not bound by d (Example 2's straggler);
- periodic: `length` attacked steps out of every `period` (the one-second interval figures);
- live commands at step boundaries: force / release / exempt a receiver, change alpha and d,
  stop every attack.

:class:`AttackProcess` is the logic, vectorised over R runs and fed one uniform per chain and
step; the batched engine drives it with its pre-drawn uniforms. :class:`AttackModel` is one
run of it with the reference streams (testudo.agents.noise), for the simulator and the proxy.
One uniform is drawn per chain and step whatever happens, so live toggles never shift the
random streams: the same seed gives the same draws with and without a dashboard.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from testudo.agents.delivery import Links
from testudo.agents.noise import attack_rng, link_rng
from testudo.errors import CommandError
from testudo.messages import AttackCommand, Enable, Mode, SetAttack, SetMode, StopAll
from testudo.scenario import Scenario


def effective_attack_rate(alpha: float, d: int) -> float:
    """Stationary share of attacked steps of Bernoulli(alpha) with runs capped at d.

    The run length r = 0..d is a Markov chain with stationary weights alpha^r, so the rate is
    (alpha + ... + alpha^d) / (1 + alpha + ... + alpha^d).
    """
    powers = [alpha**r for r in range(d + 1)]
    return sum(powers[1:]) / sum(powers)


def attack_chains(scenario: Scenario) -> tuple:
    """The attack chains in order: followers 1..N (scope "receiver") or the directed edges
    (sender, receiver) in :class:`Links` order (scope "link")."""
    if scenario.attack.scope == "receiver":
        return tuple(a.id for a in scenario.agents[1:])
    return Links.of(scenario).pairs


def chain_rng(scenario: Scenario, run: int, chain) -> np.random.Generator:
    """The reference stream of one attack chain (a receiver id or a (sender, receiver) pair)."""
    seed = scenario.run.seed
    return attack_rng(seed, run, chain) if isinstance(chain, int) else link_rng(seed, run, *chain)


@dataclasses.dataclass(frozen=True, eq=False)
class AttackDecision:
    """What the network does at one step: receivers attacked and directed edges dropped.

    `drop` is the same as an [edge] mask in testudo.agents.delivery.Links order.
    """

    step: int
    attacked: tuple[int, ...]
    dropped_edges: tuple[tuple[int, int], ...]
    drop: np.ndarray


class AttackProcess:
    """The DoS of one scenario for `runs` runs at once (arrays [run, chain])."""

    def __init__(self, scenario: Scenario, *, runs: int = 1) -> None:
        cfg = scenario.attack
        self.links = Links.of(scenario)
        self.scope = cfg.scope
        self.probability = cfg.probability
        self.max_burst = cfg.max_burst
        self.enabled = True
        self.followers = tuple(a.id for a in scenario.agents[1:])
        self.mode: dict[int, Mode] = dict.fromkeys(self.followers, "auto")
        self._masks = self._mode_masks()
        self._targeted = np.isin(self.followers, cfg.targets)
        self._windows, self._periodic = cfg.windows, cfg.periodic
        self._rcv = self.links.receiver - 1  # each edge's receiver among the followers
        # In-edges per follower as a padded table; the pad points at an always-False slot.
        per = [list(range(self.links.into(r).start, self.links.into(r).stop)) for r in
               self.followers]  # fmt: skip
        width = max(len(p) for p in per)
        self._table = np.array([p + [len(self.links)] * (width - len(p)) for p in per])
        chains = len(self.followers) if self.scope == "receiver" else len(self.links)
        self.burst = np.zeros((runs, chains), dtype=np.int64)

    def scheduled(self, step: int) -> np.ndarray:
        """[follower] bool: attacked at `step` by a window or a periodic attack."""
        on = np.zeros(len(self.followers), dtype=bool)
        if not (self._windows or self._periodic):
            return on
        for w in self._windows:
            if w.start <= step < w.stop:
                on[[a - 1 for a in w.agents]] = True
        for p in self._periodic:
            if step >= p.phase and (step - p.phase) % p.period < p.length:
                on[[a - 1 for a in p.agents]] = True
        return on

    def step(self, k: int, uniforms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The attack at step k from one uniform per run and chain, [run, chain].

        Returns (attacked [run, follower], drop [run, edge]) and advances the burst counters.
        """
        auto, force, off = self._masks
        active = self.enabled & auto & self._targeted
        forced = self.enabled & ~off & (force | self.scheduled(k))
        alpha, d = self.probability, self.max_burst
        if self.scope == "receiver":
            hit = active & (self.burst < d) & (uniforms < alpha)
            attacked = hit | forced
            drop = np.take(attacked, self._rcv, axis=-1)
        else:
            hit = active[self._rcv] & (self.burst < d) & (uniforms < alpha)
            drop = hit | forced[self._rcv]
            padded = np.concatenate([drop, np.zeros((*drop.shape[:-1], 1), bool)], axis=-1)
            attacked = np.take(padded, self._table, axis=-1).any(axis=-1)
        self.burst = np.where(hit, self.burst + 1, 0)
        return attacked, drop

    def apply(self, command: AttackCommand) -> AttackCommand:
        """Apply one live command; returns it as it took effect (what gets recorded)."""
        if isinstance(command, SetMode):
            if command.agent not in self.mode:
                raise CommandError(f"agent: {command.agent!r} is not a follower id")
            self.mode[command.agent] = command.mode
        elif isinstance(command, SetAttack):
            a, d = command.probability, command.max_burst
            if a is not None and not 0.0 <= a <= 1.0:
                raise CommandError(f"probability: {a!r} is not in [0, 1]")
            if d is not None and d < 0:
                raise CommandError(f"max_burst: {d!r} is not a whole number >= 0")
            self.probability = self.probability if a is None else float(a)
            self.max_burst = self.max_burst if d is None else d
        elif isinstance(command, StopAll):
            self.enabled = False
            self.mode = dict.fromkeys(self.mode, "auto")
        elif isinstance(command, Enable):
            self.enabled = True
        else:
            raise CommandError(f"{command!r} is not an attack command")
        self._masks = self._mode_masks()
        return command

    def _mode_masks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """[follower] bool masks of the modes auto, force and off."""
        modes = np.array([self.mode[r] for r in self.followers])
        return modes == "auto", modes == "force", modes == "off"


class AttackModel(AttackProcess):
    """One run of the attack, drawing from the reference streams (testudo.agents.noise)."""

    def __init__(self, scenario: Scenario, *, run: int = 0) -> None:
        super().__init__(scenario, runs=1)
        self._rngs = [chain_rng(scenario, run, c) for c in attack_chains(scenario)]

    def decide(self, step: int) -> AttackDecision:
        """The attack at `step` (steps must be decided in order: the streams advance)."""
        u = np.array([[g.random() for g in self._rngs]])
        attacked, drop = self.step(step, u)
        hit = [r for r, a in zip(self.followers, attacked[0].tolist(), strict=True) if a]
        pairs = self.links.pairs
        edges = tuple(pairs[e] for e in np.flatnonzero(drop[0]).tolist())
        return AttackDecision(step, tuple(hit), edges, drop[0])
