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
- plug-in attackers ([[attack.plugin]]): users' classes, asked per step by
  :class:`AttackModel` and held to their bounds by the burst rule the Bernoulli chains use
  (testudo.agents.attack_models.burst_bounded); their hosting and their live commands are
  testudo.agents.plugin_attack's.

:class:`AttackProcess` is the logic, vectorised over R runs and fed one uniform per chain and
step; the batched engine drives it with its pre-drawn uniforms. :class:`AttackModel` is one
run of it with the reference streams (testudo.agents.attack_streams), for the simulator and
the proxy. One uniform is drawn per chain and step whatever happens, so live toggles never
shift the random streams: the same seed gives the same draws with and without a dashboard.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from testudo.agents.attack_models import DelayDraw, burst_bounded, process_of
from testudo.agents.attack_streams import (
    attack_chains,
    chain_rng,
    model_streams,
    model_units,
    model_widths,
)
from testudo.agents.deception import Deceiver, DeceptionStep
from testudo.agents.delivery import Links
from testudo.agents.plugin_attack import PluginHost, inject_step
from testudo.model.attack_config import DelayModel, FaultModel, retune
from testudo.model.attack_schedule import schedule_name
from testudo.model.errors import CommandError
from testudo.model.messages import (
    AttackCommand,
    Enable,
    Mode,
    Packet,
    SetAttack,
    SetMode,
    Stall,
    StopAll,
    SwitchModel,
    TuneModel,
)
from testudo.model.scenario import Scenario


def effective_attack_rate(alpha: float, d: int) -> float:
    """Stationary share of attacked steps of Bernoulli(alpha) with runs capped at d.

    The run length r = 0..d is a Markov chain with stationary weights alpha^r, so the rate is
    (alpha + ... + alpha^d) / (1 + alpha + ... + alpha^d).
    """
    powers = [alpha**r for r in range(d + 1)]
    return sum(powers[1:]) / sum(powers)


@dataclasses.dataclass(frozen=True, eq=False)
class StepAttack:
    """The network's decision at one step, over runs.

    Attributes:
        attacked: [run, follower] bool: some attack hit the receiver (or one of its links).
        drop: [run, edge] bool in :class:`Links` order.
        tau: [run, edge] int, each packet's delay (None: no delay model).
        parts: (name, [run, edge] bool) per attacking source, only when asked for.
        hits: (name, [run, unit] bool) per loss model (markov, budget), only when asked for.
    """

    attacked: np.ndarray
    drop: np.ndarray
    tau: np.ndarray | None
    parts: tuple[tuple[str, np.ndarray], ...] = ()
    hits: tuple[tuple[str, np.ndarray], ...] = ()


@dataclasses.dataclass(frozen=True, eq=False)
class AttackDecision:
    """What the network does at one step: receivers attacked and directed edges dropped.

    `drop` is the same as an [edge] mask in testudo.agents.delivery.Links order.
    """

    step: int
    attacked: tuple[int, ...]
    dropped_edges: tuple[tuple[int, int], ...]
    drop: np.ndarray
    tau: np.ndarray | None = None  # [edge] delays, None without delay models
    parts: tuple[tuple[str, np.ndarray], ...] = ()  # (source, [edge] bool)
    hits: dict[str, list[list[int]]] = dataclasses.field(default_factory=dict)  # model -> units
    deception: DeceptionStep | None = None  # injections and replays (testudo.agents.deception)
    clipped: dict[str, list[list[int]]] = dataclasses.field(default_factory=dict)  # plug-ins

    def droppers(self, edge: int) -> list[str]:
        """The sources that attack `edge` at this step."""
        return [name for name, mask in self.parts if mask[edge]]


class AttackProcess:
    """The DoS of one scenario for `runs` runs at once (arrays [run, chain]).

    The Bernoulli chains as the paper has them, and every fault model of the scenario's
    [attack] tables (testudo.agents.attack_models); a receiver (or link) is attacked at a step
    when any of them attacks it. `detail` keeps each source's own drops (for the records).
    """

    def __init__(self, scenario: Scenario, *, runs: int = 1, detail: bool = False) -> None:
        cfg = scenario.attack
        self.links = Links.of(scenario)
        self.scope = cfg.scope
        self.probability = cfg.probability
        self.max_burst = cfg.max_burst
        self.enabled = True
        self.detail = detail
        self.followers = tuple(a.id for a in scenario.agents[1:])
        self.mode: dict[int, Mode] = dict.fromkeys(self.followers, "auto")
        self._masks = self._mode_masks()
        self._targeted = np.isin(self.followers, cfg.targets)
        self._windows, self._periodic = cfg.windows, cfg.periodic
        self._schedules = cfg.schedule
        # per [[attack.schedule]] table ("schedule[i]", a live switch), the receivers it may hit
        self._schedule_on = [np.ones(len(self.followers), dtype=bool) for _ in cfg.schedule]
        self._rcv = self.links.receiver - 1  # each edge's receiver among the followers
        edge_at = {p: e for e, p in enumerate(self.links.pairs)}
        self._schedule_edges = [np.array([edge_at[q] for q in s.links], dtype=np.int64)
                                for s in cfg.schedule]  # fmt: skip
        # In-edges per follower as a padded table; the pad points at an always-False slot.
        per = [list(range(self.links.into(r).start, self.links.into(r).stop)) for r in
               self.followers]  # fmt: skip
        width = max(len(p) for p in per)
        self._table = np.array([p + [len(self.links)] * (width - len(p)) for p in per])
        chains = len(self.followers) if self.scope == "receiver" else len(self.links)
        self.burst = np.zeros((runs, chains), dtype=np.int64)
        # Fault models: config, process, unit -> follower index or edge index, live switches.
        self.models: list[FaultModel] = list(cfg.models)
        edge_of = {p: e for e, p in enumerate(self.links.pairs)}
        self._units, self._unit_rcv, self._procs, self._switch = [], [], [], []
        for m in self.models:
            units = model_units(scenario, m)
            on_edges = isinstance(m, DelayModel) or m.reach.scope == "link"
            idx = [edge_of[u] for u in units] if on_edges else [u - 1 for u in units]
            rcv = [u[1] - 1 for u in units] if on_edges else [u - 1 for u in units]
            self._units.append((on_edges, np.array(idx, dtype=np.int64)))
            self._unit_rcv.append(np.array(rcv, dtype=np.int64))
            self._procs.append(process_of(m, runs, len(units)))
            self._switch.append(np.ones(len(units), dtype=bool))
        self.has_delay = any(isinstance(m, DelayModel) for m in self.models)
        self._deception_names = tuple(d.name for d in cfg.deceptions)
        self._plugin_names = tuple(p.name for p in cfg.plugin)
        # each unit as the record names it: [receiver] or [sender, receiver]
        self._unit_names = [
            [[u] if isinstance(u, int) else list(u) for u in model_units(scenario, m)]
            for m in self.models
        ]

    def model_names(self) -> tuple[str, ...]:
        """The fault models' names, "markov[0]", "budget[0]", ..., in scenario order."""
        return tuple(m.name for m in self.models)

    def scheduled(self, step: int) -> np.ndarray:
        """[follower] bool: attacked at `step` by a window, a periodic attack or a schedule."""
        on = np.zeros(len(self.followers), dtype=bool)
        if not (self._windows or self._periodic or self._schedules):
            return on
        for w in self._windows:
            if w.start <= step < w.stop:
                on[[a - 1 for a in w.agents]] = True
        for p in self._periodic:
            if step >= p.phase and (step - p.phase) % p.period < p.length:
                on[[a - 1 for a in p.agents]] = True
        for s, allowed in zip(self._schedules, self._schedule_on, strict=True):
            if s.scope == "receiver" and s.active(step):
                on[[a - 1 for a in s.agents if allowed[a - 1]]] = True
        return on

    def scheduled_links(self, step: int) -> np.ndarray | None:
        """[edge] bool: the links a link-scope [[attack.schedule]] attacks at `step` (None:
        no such table)."""
        out = None
        for s, allowed, idx in zip(self._schedules, self._schedule_on, self._schedule_edges,
                                   strict=True):  # fmt: skip
            if s.scope != "link":
                continue
            if out is None:
                out = np.zeros(len(self.links), dtype=bool)
            if s.active(step):
                out[idx[allowed[self._rcv[idx]]]] = True
        return out

    def step(
        self, k: int, uniforms: np.ndarray, extra: list[np.ndarray] | None = None
    ) -> StepAttack:
        """The attack at step k from one uniform per run and Bernoulli chain, [run, chain], and
        each fault model's uniforms of the step, [run, unit, width] (scenario.attack.models
        order). Advances every chain."""
        auto, force, off = self._masks
        active = self.enabled & auto & self._targeted
        scheduled = self.scheduled(k)
        forced = self.enabled & ~off & (force | scheduled)
        alpha, d = self.probability, self.max_burst
        parts: list[tuple[str, np.ndarray]] = []
        hits: list[tuple[str, np.ndarray]] = []  # per loss model, [run, unit]
        if self.scope == "receiver":
            hit, burst = burst_bounded(active & (uniforms < alpha), self.burst, d)
            rec_hit, edge_hit = hit | forced, None
            if self.detail:
                parts.append(("bernoulli", np.take(hit, self._rcv, axis=-1)))
        else:
            hit, burst = burst_bounded(active[self._rcv] & (uniforms < alpha), self.burst, d)
            rec_hit, edge_hit = forced, hit
            if self.detail:
                parts.append(("bernoulli", hit))
        sched = (self.enabled & ~off & scheduled)[self._rcv]
        on_links = self.scheduled_links(k)
        if on_links is not None:  # link-scope schedules drop their edges alone
            on_links &= (self.enabled & ~off)[self._rcv]
            sched = sched | on_links
            edge_hit = np.broadcast_to(on_links, (*hit.shape[:-1], len(self.links))) | (
                False if edge_hit is None else edge_hit
            )
        if self.detail:
            shape = (*hit.shape[:-1], len(self._rcv))
            parts.append(("schedule", np.broadcast_to(sched, shape)))
            parts.append(("forced", np.broadcast_to((self.enabled & force)[self._rcv], shape)))
        self.burst = burst
        lead = hit.shape[:-1]  # the runs
        tau = None
        if self.models:
            # per run: with scope "link" rec_hit is the schedule alone, one row for every run
            rec_hit = np.array(np.broadcast_to(rec_hit, (*lead, len(self.followers))))
            exempt = off | (not self.enabled)
            for i, (m, proc) in enumerate(zip(self.models, self._procs, strict=True)):
                on_edges, idx = self._units[i]
                on = self._switch[i] & ~exempt[self._unit_rcv[i]] & m.reach.active(k)
                u = extra[i] if extra is not None else None
                out = proc.step(u, on)
                if isinstance(proc, DelayDraw):
                    if tau is None:
                        tau = np.zeros((*lead, len(self.links)), dtype=np.int64)
                    tau[..., idx] = np.maximum(tau[..., idx], out)
                    continue
                if on_edges:
                    if edge_hit is None:
                        edge_hit = np.zeros((*lead, len(self.links)), dtype=bool)
                    edge_hit[..., idx] |= out
                    if self.detail:
                        mask = np.zeros((*lead, len(self.links)), dtype=bool)
                        mask[..., idx] = out
                        parts.append((m.name, mask))
                        hits.append((m.name, out))
                else:
                    rec_hit[..., idx] |= out
                    if self.detail:
                        full = np.zeros((*lead, len(self.followers)), dtype=bool)
                        full[..., idx] = out
                        parts.append((m.name, np.take(full, self._rcv, axis=-1)))
                        hits.append((m.name, out))
        drop = np.take(rec_hit, self._rcv, axis=-1)
        attacked = rec_hit
        if edge_hit is not None:
            drop = drop | edge_hit
            padded = np.concatenate([edge_hit, np.zeros((*edge_hit.shape[:-1], 1), bool)], axis=-1)
            attacked = attacked | np.take(padded, self._table, axis=-1).any(axis=-1)
        return StepAttack(attacked, drop, tau, tuple(parts), tuple(hits))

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
        elif isinstance(command, SwitchModel) and command.model in self.schedule_names():
            self._switch_schedule(command)
        elif isinstance(command, SwitchModel):
            i = self._model_index(command.model)
            if command.target is None:
                self._switch[i][:] = command.on
            elif command.target not in self.followers:
                raise CommandError(f"target: {command.target!r} is not a follower id")
            else:
                hit = self._unit_rcv[i] == command.target - 1
                if not hit.any():
                    raise CommandError(
                        f"target: model {command.model} does not reach agent {command.target}"
                    )
                self._switch[i][hit] = command.on
        elif isinstance(command, TuneModel):
            i = self._model_index(command.model)
            try:
                self.models[i] = retune(self.models[i], dict(command.values))
            except ValueError as exc:
                raise CommandError(str(exc)) from None
            self._procs[i].cfg = self.models[i]
        elif isinstance(command, Stall):  # real time: the agent's own process applies it
            raise CommandError("stall: only in a real-time run (testudo run --realtime)")
        else:
            raise CommandError(f"{command!r} is not an attack command")
        self._masks = self._mode_masks()
        return command

    def schedule_names(self) -> tuple[str, ...]:
        """The live names of the [[attack.schedule]] tables: schedule[0], schedule[1], ..."""
        return tuple(schedule_name(i) for i in range(len(self._schedules)))

    def _switch_schedule(self, command: SwitchModel) -> None:
        i = self.schedule_names().index(command.model)
        if command.target is None:
            self._schedule_on[i][:] = command.on
        elif command.target not in self._schedules[i].receivers:
            raise CommandError(f"target: {command.model} does not reach agent {command.target}")
        else:
            self._schedule_on[i][command.target - 1] = command.on

    def _model_index(self, name: str) -> int:
        for i, m in enumerate(self.models):
            if m.name == name:
                return i
        known = ", ".join([m.name for m in self.models] + list(self._deception_names)
                          + list(self._plugin_names)
                          + list(self.schedule_names()))  # fmt: skip
        known = known or "none in this scenario"
        raise CommandError(f"model: {name!r} is not a fault model of the scenario ({known})")

    def _mode_masks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """[follower] bool masks of the modes auto, force and off."""
        modes = np.array([self.mode[r] for r in self.followers])
        return modes == "auto", modes == "force", modes == "off"


class AttackModel(AttackProcess):
    """One run of the attack, drawing from the reference streams (testudo.agents.noise)."""

    def __init__(self, scenario: Scenario, *, run: int = 0) -> None:
        super().__init__(scenario, runs=1, detail=True)
        self._rngs = [chain_rng(scenario, run, c) for c in attack_chains(scenario)]
        self._model_rngs = model_streams(scenario, run)
        self._widths = model_widths(scenario)
        self.deceiver = Deceiver(scenario, run=run) if scenario.attack.deceptions else None
        self.plugins = PluginHost(scenario, self.links, run=run) if scenario.attack.plugin else None
        # the Bernoulli DoS alone: decide() on Python values (_decide_plain)
        self.plain = (
            self.scope == "receiver"
            and not self.models
            and self.deceiver is None
            and self.plugins is None
            and not (self._windows or self._periodic or self._schedules)
        )
        self._targets = self._targeted.tolist()
        self._rcv_list = self._rcv.tolist()
        self._masks_of: tuple | None = None  # the _masks whose lists _lists holds
        self._lists: tuple[list[bool], list[bool], list[bool]] = ([], [], [])

    def apply(self, command: AttackCommand) -> AttackCommand:
        """Apply one live command (a deception attack's or a plug-in's switch or retune
        included: PluginHost.command, Deceiver.command)."""
        if isinstance(command, SwitchModel | TuneModel):
            owner: PluginHost | Deceiver | None = None
            if self.plugins is not None and command.model in self.plugins.names:
                owner = self.plugins
            elif self.deceiver is not None and command.model in self.deceiver.names:
                owner = self.deceiver
            if owner is not None:
                target = command.target if isinstance(command, SwitchModel) else None
                if target is not None and target not in self.followers:
                    raise CommandError(f"target: {target!r} is not a follower id")
                return owner.command(command)
        return super().apply(command)

    def decide(
        self,
        step: int,
        packets: Mapping[int, Packet] | None = None,
        truth: np.ndarray | None = None,
    ) -> AttackDecision:
        """The attack at `step` (steps must be decided in order: the streams advance).

        `packets` (sender -> its packet of the step) and `truth` ([agent, n] true states) are
        what a plug-in attacker may see (testudo.agents.plugin_attack); others ignore them."""
        if self.plain:
            return self._decide_plain(step)
        u = np.array([[g.random() for g in self._rngs]])
        extra = [np.array([[g.random(w) for g in gs]]).reshape(1, len(gs), w)
                 for gs, w in zip(self._model_rngs, self._widths, strict=True)]  # fmt: skip
        att = self.step(step, u, extra)
        hit = [r for r, a in zip(self.followers, att.attacked[0].tolist(), strict=True) if a]
        pairs = self.links.pairs
        edges = tuple(pairs[e] for e in np.flatnonzero(att.drop[0]).tolist())
        tau = None if att.tau is None else att.tau[0]
        parts = tuple((name, mask[0]) for name, mask in att.parts)
        units = {m.name: self._unit_names[i] for i, m in enumerate(self.models)}
        hits = {
            name: [units[name][u] for u in np.flatnonzero(mask[0]).tolist()]
            for name, mask in att.hits
        }
        deception = None
        if self.deceiver is not None:
            _, _, off = self._masks
            exempt = frozenset(r for r, o in zip(self.followers, off.tolist(), strict=True)
                               if o or not self.enabled)  # fmt: skip
            deception = self.deceiver.draw(step, exempt=exempt)
        if self.plugins is None:
            return AttackDecision(step, tuple(hit), edges, att.drop[0], tau, parts, hits,
                                  deception)  # fmt: skip
        _, _, off = self._masks
        own = self.plugins.step(step, packets, truth, off | (not self.enabled))
        drop, attacked = att.drop[0].copy(), att.attacked[0].copy()
        for p in own:
            drop |= p.drop
            attacked |= p.hit
            hits[p.name] = p.done
        parts += tuple((p.name, p.drop) for p in own)
        hit = [r for r, a in zip(self.followers, attacked.tolist(), strict=True) if a]
        edges = tuple(pairs[e] for e in np.flatnonzero(drop).tolist())
        clipped = {p.name: p.clipped for p in own if p.clipped}
        deception = inject_step(step, own, deception)  # type: ignore[assignment]
        return AttackDecision(step, tuple(hit), edges, drop, tau, parts, hits, deception,
                              clipped)  # fmt: skip

    def _decide_plain(self, step: int) -> AttackDecision:
        """decide() of the Bernoulli DoS alone (scope "receiver"; no fault model, window,
        periodic attack or deception): the same draws, comparisons and decision as step()
        makes over its [run, chain] arrays, on Python values (those arrays over one run were
        a third of the proxy's step)."""
        if self._masks_of is not self._masks:
            self._masks_of, self._lists = self._masks, tuple(m.tolist() for m in self._masks)
        auto, force, off = self._lists
        on, alpha, d = self.enabled, self.probability, self.max_burst
        burst = self.burst[0].tolist()
        hit, rec_hit, forced_part = [], [], []
        for c, g in enumerate(self._rngs):
            u = g.random()  # one per chain and step, in chain order, as step() draws them
            h = on and auto[c] and self._targets[c] and burst[c] < d and u < alpha
            burst[c] = burst[c] + 1 if h else 0
            hit.append(h)
            rec_hit.append(h or (on and not off[c] and force[c]))
            forced_part.append(on and force[c])
        self.burst = np.array([burst], dtype=np.int64)
        rcv = self._rcv_list
        drop = np.array([rec_hit[r] for r in rcv], dtype=bool)
        parts = (
            ("bernoulli", np.array([hit[r] for r in rcv], dtype=bool)),
            ("schedule", np.zeros(len(rcv), dtype=bool)),  # no window, no periodic attack
            ("forced", np.array([forced_part[r] for r in rcv], dtype=bool)),
        )
        pairs = self.links.pairs
        attacked = tuple(r for r, a in zip(self.followers, rec_hit, strict=True) if a)
        edges = tuple(pairs[e] for e, x in enumerate(drop.tolist()) if x)
        return AttackDecision(step, attacked, edges, drop, None, parts, {}, None)
