"""Users' attackers ([[attack.plugin]], testudo.model.attacker) hosted inside the one attack model.

Per step k and plug-in, in this order (every driver calls :meth:`PluginHost.step` through
testudo.agents.dos.AttackModel, so `simulate` and the proxy host it alike):

1. the view: this step's packets on the plug-in's links (sees "packets" or "truth"), the true
   states (sees "truth"), and its own past asks and deeds;
2. the ask: ``decide(view)``, checked (testudo.model.attacker.checked_decide);
3. the clip, outside the plug-in: a unit switched off (live, or a receiver set "off", or the
   attack stopped, or outside [start, stop)) drops nothing; then the burst bound d by the very
   rule that bounds the Bernoulli DoS (testudo.agents.attack_models.burst_bounded), then the
   duration budget by the [[attack.budget]] recursion (BudgetAttack, greedy on the ask).
   An ask of a unit that is on but not done is `clipped` on the record.

The plug-in is asked at every step whatever happens (switched off too), so that a live toggle
never shifts the plug-in's own random draws.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np

from testudo.agents.attack_models import BudgetAttack, burst_bounded
from testudo.agents.delivery import Links
from testudo.agents.noise import Stream, attack_rng, link_rng, stream
from testudo.model.attack_config import BudgetDoS
from testudo.model.attacker import (
    AttackerContext,
    AttackView,
    PacketView,
    PluginAttack,
    build_attacker,
    checked_decide,
)
from testudo.model.errors import CommandError
from testudo.model.messages import Deceived, Packet, SwitchModel, TuneModel
from testudo.model.scenario import Scenario


class TrueStates(NamedTuple):
    """True states as a real-time proxy knows them (testudo.agents.plugin_sight).

    Attributes:
        x: [agent, n] each agent's newest true state received (NaN: none yet).
        step: [agent] int, the step of each row (-1: none yet).
    """

    x: np.ndarray
    step: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class PluginStep:
    """One plug-in's part of one step.

    Attributes:
        name: the model's name.
        drop: [edge] bool in Links order: the edges it drops (after the clip).
        hit: [follower] bool: receivers it attacked (a unit done).
        done: the units done, as the record names them ([r] or [s, r]).
        clipped: the units asked for but clipped by the budget.
        inject: (sender, receiver) -> the n-vector added to x^ this step.
    """

    name: str
    drop: np.ndarray
    hit: np.ndarray
    done: list[list[int]]
    clipped: list[list[int]]
    inject: dict[tuple[int, int], np.ndarray]


class _Hosted:
    """One plug-in for one run: its attacker, its units' edges, its clip state and history."""

    def __init__(self, sc: Scenario, links: Links, cfg: PluginAttack, index: int, run: int):
        self.cfg = cfg
        reach = cfg.reach
        units = reach.units
        edge_of = {p: e for e, p in enumerate(links.pairs)}
        self.mask = np.zeros((len(units), len(links)), dtype=bool)  # [unit, edge]
        for i, u in enumerate(units):
            if reach.scope == "receiver":
                self.mask[i, links.into(u)] = True
            else:
                self.mask[i, edge_of[u]] = True
        self.rcv = np.array([u - 1 if isinstance(u, int) else u[1] - 1 for u in units], dtype=int)
        self.pairs = links.pairs
        self.edges = tuple(links.pairs[e] for e in np.flatnonzero(self.mask.any(axis=0)))
        self.senders = sorted({s for s, _ in self.edges})
        self.names = [[u] if isinstance(u, int) else list(u) for u in units]
        seed = sc.run.seed
        bern = tuple(attack_rng(seed, run, u) if isinstance(u, int) else link_rng(seed, run, *u)
                     for u in units)  # fmt: skip
        budget = None if cfg.kappa is None else (cfg.kappa, cfg.T)
        self.ctx = AttackerContext(cfg.name, sc, cfg.sees, reach.scope, units, self.edges,
                                   cfg.max_burst, budget, run,  # type: ignore[arg-type]
                                   stream(Stream.PLUGIN, seed, run, index), bern)  # fmt: skip
        self.attacker = build_attacker(cfg.spec, self.ctx)
        self.burst = np.zeros(len(units), dtype=np.int64)
        self.budget = None
        if cfg.kappa is not None:
            assert cfg.T is not None
            self.budget = BudgetAttack(BudgetDoS(cfg.name, reach, cfg.kappa, cfg.T), 1, len(units))
        self.switch = np.ones(len(units), dtype=bool)
        rows = max(sc.run.steps, 1)
        self.asked = np.zeros((rows, len(units)), dtype=bool)
        self.done = np.zeros_like(self.asked)

    def view(self, k: int, packets: Mapping[int, Packet] | None, truth) -> AttackView:
        if k >= len(self.asked):  # a run longer than the file says (a real-time overrun)
            more = np.zeros((len(self.asked), self.asked.shape[1]), dtype=bool)
            self.asked, self.done = np.vstack([self.asked, more]), np.vstack([self.done, more])
        seen = None
        if self.cfg.sees != "nothing":
            got = packets or {}
            seen = {s: PacketView(s, got[s].step, _ro(np.array(got[s].x_hat, dtype=float)),
                                  _ro(np.array(got[s].u_prev, dtype=float)))
                    for s in self.senders if s in got}  # fmt: skip
        states = at = None
        if self.cfg.sees == "truth" and truth is not None:
            if isinstance(truth, TrueStates):  # real time: the newest states the proxy had
                states, at = _ro(truth.x.copy()), _ro(truth.step.copy())
            else:
                states = _ro(np.array(truth, dtype=float))
                at = _ro(np.full(len(states), k, dtype=np.int64))
        return AttackView(k, seen, states, _ro(self.asked[:k]), _ro(self.done[:k]), at)

    def step(self, k: int, packets, truth, exempt: np.ndarray) -> PluginStep:
        view = self.view(k, packets, truth)
        return self.clip(k, *checked_decide(self.attacker, view, self.ctx), exempt)

    def clip(self, k: int, asked: np.ndarray, inject, exempt: np.ndarray) -> PluginStep:
        """Step k's ask held to the budget (the module's steps 3), on the record."""
        on = self.switch & ~exempt[self.rcv] & self.cfg.reach.active(k)
        want = asked & on
        d = self.cfg.max_burst
        allowed = want
        if self.budget is not None:  # charged only for what the burst bound lets through
            u = np.zeros((1, len(want), 1))  # greedy: the budget draws nothing
            allowed = self.budget.step(u, (want & (self.burst < d))[None, :])[0]
        done, self.burst = burst_bounded(allowed, self.burst, d)
        self.asked[k], self.done[k] = asked, done
        clipped = want & ~done
        drop = self.mask[done].any(axis=0)
        hit = np.zeros(len(exempt), dtype=bool)
        hit[self.rcv[done]] = True
        injected: dict[tuple[int, int], np.ndarray] = {}
        if inject is not None:
            for i in np.flatnonzero(on).tolist():
                if inject[i].any():
                    for e in np.flatnonzero(self.mask[i]).tolist():
                        injected[self.pairs[e]] = inject[i]
        return PluginStep(self.cfg.name, drop, hit,
                          [self.names[i] for i in np.flatnonzero(done).tolist()],
                          [self.names[i] for i in np.flatnonzero(clipped).tolist()],
                          injected)  # fmt: skip


def _ro(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class PluginHost:
    """Every [[attack.plugin]] of one run of a scenario (file order)."""

    def __init__(self, sc: Scenario, links: Links, *, run: int = 0) -> None:
        self.hosted = []
        for i, cfg in enumerate(sc.attack.plugin):
            self.hosted.append(_Hosted(sc, links, cfg, i, run))
        self.names = tuple(c.name for c in sc.attack.plugin)
        self.sees_packets = any(c.sees != "nothing" for c in sc.attack.plugin)
        self.sees_truth = any(c.sees == "truth" for c in sc.attack.plugin)

    def step(
        self, k: int, packets: Mapping[int, Packet] | None, truth, exempt: np.ndarray
    ) -> list[PluginStep]:
        """Every plug-in's step k. `exempt`: [follower] bool, receivers no attack may touch
        now (a live "off", or the attack stopped)."""
        return [h.step(k, packets, truth, exempt) for h in self.hosted]

    def switch(self, name: str, target: int | None, on: bool) -> bool:
        """A live switch of plug-in `name` (all its units, or those of receiver `target`);
        False when the plug-in does not reach `target`."""
        h = self.hosted[self.names.index(name)]
        hit = np.ones(len(h.rcv), dtype=bool) if target is None else h.rcv == target - 1
        if not hit.any():
            return False
        h.switch[hit] = on
        return True

    def command(self, command: SwitchModel | TuneModel) -> SwitchModel | TuneModel:
        """A live command to plug-in `command.model`: on or off (all its units, or one
        receiver's, a follower id the caller has checked), or its params set live, each
        becoming the attribute of that name, which the instance must already have.

        Args:
            command: the switch or the retune.

        Raises:
            CommandError: a target the plug-in does not reach, or a value that is not a live
                parameter or not of its parameter's type (then none is set).
        """
        if isinstance(command, SwitchModel):
            if not self.switch(command.model, command.target, command.on):
                raise CommandError(
                    f"target: model {command.model} does not reach agent {command.target}"
                )
            return command
        hosted = self.hosted[self.names.index(command.model)]
        for k, v in _live_values(hosted, command).items():
            setattr(hosted.attacker, k, v)
        return command


def _live_values(hosted: _Hosted, command: TuneModel) -> dict[str, object]:
    """A retune's values, each checked against the plug-in's params and cast to its type."""
    params = dict(hosted.cfg.spec.params)
    for k in command.values:
        if k not in params or not hasattr(hosted.attacker, k):
            known = ", ".join(p for p in params if hasattr(hosted.attacker, p)) or "none"
            raise CommandError(f"{k}: not a live parameter of {command.model} ({known})")
    new: dict[str, object] = {}
    for k, v in command.values.items():  # all checked before any is set
        was = params[k]
        if isinstance(was, int) and not isinstance(was, bool):
            if not (isinstance(v, int | float) and float(v).is_integer()):
                raise CommandError(f"{k}: {v!r} is not a whole number")
            new[k] = int(v)
        elif isinstance(was, float):
            if not isinstance(v, int | float):
                raise CommandError(f"{k}: {v!r} is not a number")
            new[k] = float(v)
        else:
            new[k] = v
    return new


@dataclasses.dataclass(frozen=True, eq=False)
class InjectStep:
    """The plug-ins' injections of one step, after the built-in deceptions (if any): the
    delivery rule's `deception` (testudo.agents.delivery)."""

    step: int
    inject: dict[tuple[int, int], tuple[np.ndarray, tuple[str, ...]]]
    first: object | None = None  # the built-in DeceptionStep of the step

    def apply(
        self, receiver: int, packets: Mapping[int, Packet]
    ) -> tuple[Mapping[int, Packet], tuple[Deceived, ...]]:
        """`packets` as `receiver` gets them, and the ground truth of those changed."""
        out, truth = packets, ()
        if self.first is not None:
            out, truth = self.first.apply(receiver, packets)  # type: ignore[attr-defined]
        changed = {}
        for s, p in out.items():
            got = self.inject.get((s, receiver))
            if got is None:
                continue
            x = np.array(p.x_hat, dtype=float) + got[0]
            changed[s] = (Packet(p.step, s, x.tolist(), p.u_prev), got[1])
        if not changed:
            return out, truth
        before = {d.sender: d for d in truth}
        out = dict(out) | {s: q for s, (q, _) in changed.items()}
        records = {d.sender: d for d in truth}
        for s, (q, names) in changed.items():
            old = before.get(s)
            attacks = (list(old.attacks) if old else []) + list(names)
            records[s] = Deceived(s, packets[s].step, attacks, packets[s], q,
                                  old.source if old else None)  # fmt: skip
        return out, tuple(records[s] for s in sorted(records))


def inject_step(k: int, parts: list[PluginStep], first: object | None) -> object | None:
    """The step's deception: the built-in one, with the plug-ins' injections after it."""
    inject: dict[tuple[int, int], tuple[np.ndarray, tuple[str, ...]]] = {}
    for p in parts:
        for e, v in p.inject.items():
            old = inject.get(e)
            inject[e] = (v, (p.name,)) if old is None else (old[0] + v, (*old[1], p.name))
    if not inject:
        return first
    return InjectStep(k, inject, first)


def proxy_problem(sc: Scenario, *, realtime: bool = False) -> str | None:
    """Why the proxy cannot host `sc` (None: it can). In real time (`realtime`, or the file's
    run.mode) every plug-in runs (testudo.agents.plugin_sight says what it sees). In lockstep
    a plug-in that sees "truth" cannot: step k's inboxes are fixed before any agent has a
    state of step k, and the lockstep proxy does not take the agents' states."""
    if realtime or sc.run.realtime:
        return None
    for i, p in enumerate(sc.attack.plugin):
        if p.sees == "truth":
            return (
                f'{sc.path}: attack.plugin[{i}].sees: "truth" (an omniscient bound) runs in '
                "`testudo simulate` and in real time only: the lockstep proxy fixes a step's "
                "inboxes before any true state of the step exists"
            )
    return None


def restart_problem(sc: Scenario, start_step: int) -> str | None:
    """Why a proxy restarted at `start_step` would not be exact (None: it would): it rebuilds
    a plug-in's state by asking it steps 0..start_step-1 again with nothing to see, which is
    what a plug-in that sees nothing saw; one that saw packets or states cannot be rebuilt
    (their record is the recorder's, not the proxy's)."""
    if start_step <= 0:
        return None
    for i, p in enumerate(sc.attack.plugin):
        if p.sees != "nothing":
            return (
                f'{sc.path}: attack.plugin[{i}].sees: "{p.sees}": a proxy restarted at step '
                f"{start_step} cannot rebuild {p.spec.name}'s state (it saw the packets of the "
                "steps before, which the new proxy never had); the run cannot go on exactly"
            )
    return None
