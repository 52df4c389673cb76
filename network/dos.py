"""The denial-of-service process the proxy applies (and the simulator replays).

Per receiver i and step k the paper's alpha_i(k) ~ Bernoulli(alpha), with at most d = max_burst
consecutive attacked steps: after d in a row the next step is not attacked. An attacked
receiver gets none of the packets addressed to it in that step. On top of that:

- scope "link": an independent Bernoulli chain per directed edge instead of per receiver;
- targets: which receivers the Bernoulli attack may hit;
- windows: explicit step ranges per receiver, not bound by d (Example 2's straggler);
- periodic: `length` attacked steps out of every `period` (the one-second interval figures);
- live commands at step boundaries: force/release/exempt an agent, change alpha and d, stop all.

One uniform number is drawn per chain and step whatever happens, so live toggles never shift
the random streams: the same seed gives the same draws with and without a dashboard.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from agents.noise import attack_rng, link_rng
from testudo.scenario import Scenario


class CommandError(ValueError):
    """A live attack command that cannot be applied."""


@dataclasses.dataclass(frozen=True)
class AttackDecision:
    """What the network does at one step: receivers attacked and directed edges dropped."""

    step: int
    attacked: tuple[int, ...]
    dropped_edges: tuple[tuple[int, int], ...]


class _Chain:
    """A Bernoulli(alpha) attack chain with runs of at most d attacked steps."""

    def __init__(self, rng) -> None:
        self.rng = rng
        self.run = 0

    def draw(self, alpha: float, d: int, active: bool) -> bool:
        u = self.rng.random()
        hit = active and self.run < d and u < alpha
        self.run = self.run + 1 if hit else 0
        return hit


class AttackModel:
    """Decides, step by step, which receivers (or links) are attacked."""

    def __init__(self, scenario: Scenario, *, run: int = 0) -> None:
        cfg = scenario.attack
        self.scope = cfg.scope
        self.probability = cfg.probability
        self.max_burst = cfg.max_burst
        self.enabled = True
        self._targets = frozenset(cfg.targets)
        self._windows = cfg.windows
        self._periodic = cfg.periodic
        self._followers = tuple(a.id for a in scenario.agents if a.id > 0)
        self._in_edges = {
            r: tuple(sorted(e.sender for e in scenario.edges if e.receiver == r))
            for r in self._followers
        }
        seed = scenario.run.seed
        if self.scope == "receiver":
            self._chains = {r: _Chain(attack_rng(seed, run, r)) for r in self._followers}
        else:
            self._chains = {
                (s, r): _Chain(link_rng(seed, run, s, r))
                for r in self._followers
                for s in self._in_edges[r]
            }
        self.mode: dict[int, str] = {r: "auto" for r in self._followers}  # auto | force | off

    @property
    def followers(self) -> tuple[int, ...]:
        return self._followers

    def _scheduled(self, receiver: int, step: int) -> bool:
        for w in self._windows:
            if receiver in w.agents and w.start <= step < w.stop:
                return True
        for p in self._periodic:
            if receiver in p.agents and step >= p.phase and (step - p.phase) % p.period < p.length:
                return True
        return False

    def decide(self, step: int) -> AttackDecision:
        alpha, d = self.probability, self.max_burst
        dropped: list[tuple[int, int]] = []
        attacked: list[int] = []
        for r in self._followers:
            mode = self.mode[r]
            active = self.enabled and mode == "auto" and r in self._targets
            forced = (
                self.enabled and mode != "off" and (mode == "force" or self._scheduled(r, step))
            )
            if self.scope == "receiver":
                hit = self._chains[r].draw(alpha, d, active) or forced
                edges = [(s, r) for s in self._in_edges[r]] if hit else []
            else:
                edges = [
                    (s, r)
                    for s in self._in_edges[r]
                    if self._chains[(s, r)].draw(alpha, d, active) or forced
                ]
            if edges or (forced and not self._in_edges[r]):
                attacked.append(r)
            dropped.extend(edges)
        return AttackDecision(step, tuple(attacked), tuple(dropped))

    def apply(self, command: Mapping[str, Any]) -> dict[str, Any]:
        """Apply one live command; returns it normalised (what gets recorded).

        Commands: {"op": "agent", "agent": i, "mode": "force"|"auto"|"off"},
        {"op": "set", "probability": a?, "max_burst": d?}, {"op": "stop_all"},
        {"op": "enable"}.
        """
        op = command.get("op")
        if op == "agent":
            agent, mode = command.get("agent"), command.get("mode")
            if agent not in self.mode:
                raise CommandError(f"agent: {agent!r} is not a follower id")
            if mode not in ("auto", "force", "off"):
                raise CommandError(f"mode: {mode!r} is not one of auto, force, off")
            self.mode[agent] = mode
            return {"op": "agent", "agent": agent, "mode": mode}
        if op == "set":
            out: dict[str, Any] = {"op": "set"}
            if "probability" in command:
                a = command["probability"]
                if not isinstance(a, int | float) or not 0.0 <= a <= 1.0:
                    raise CommandError(f"probability: {a!r} is not in [0, 1]")
                self.probability = out["probability"] = float(a)
            if "max_burst" in command:
                d = command["max_burst"]
                if not isinstance(d, int) or isinstance(d, bool) or d < 0:
                    raise CommandError(f"max_burst: {d!r} is not a whole number >= 0")
                self.max_burst = out["max_burst"] = d
            return out
        if op == "stop_all":
            self.enabled = False
            for r in self.mode:
                self.mode[r] = "auto"
            return {"op": "stop_all"}
        if op == "enable":
            self.enabled = True
            return {"op": "enable"}
        raise CommandError(f"op: {op!r} is not a known attack command")

    def status(self) -> dict[str, Any]:
        return {
            "enabled": self.enabled,
            "probability": self.probability,
            "max_burst": self.max_burst,
            "scope": self.scope,
            "modes": {str(k): v for k, v in self.mode.items()},
        }
