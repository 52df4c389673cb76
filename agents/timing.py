"""The timing model of real-time mode: when each packet reaches its receiver, and its fate.

Transport-free, as testudo.agents.delivery is for the attacks. The in-process virtual-time
run (:class:`VirtualTiming`) and, later, the agent processes decide a receiver's side with the
same :class:`ReceiverTiming`; the replay of a record (RecordedTiming, in
testudo.agents.timing_record) takes its outcome, and fate_problems there checks any driver's
record against the model. All times are integer nanoseconds on one named clock, the
receiver's own.

Tick k of every agent is at t_k = k P (P = run.dt). Receiver i's deadline of step k is
D_k = t_k + deadline P, and i computes u(k) (9) at c_k = min(D_k, the arrival of the last of
its in-neighbours' packets of step k). The packet of step k on the edge j -> i arrives at
a = t_k + latency (the [[attack.latency]] draws plus tau P of an [[attack.delay]] model) and
its fate is

- dropped: an attack (testudo.agents.dos) dropped it; it never arrives;
- on_time: a <= D_k; it is in i's inbox of step k;
- late:    a > D_k. With late = "drop" it is never used: the predictor (7)-(8) fills in, as
  for a drop. With late = "use" it joins the inbox of the first step k' > k at which i runs
  and a <= c_k', as an older packet of age k' - k, which (7) predicts forward over that age;
- held:    a latency attack held it past the end of the run.

A stall freezes agent i from the tick of step s for `ms`: i misses every step whose tick falls
in [t_s, t_s + ms). At a missed step it sends nothing, its plant advances with its last input
held and its filter predicts without a measurement (AgentCore.miss); packets that reach it
meanwhile are used at its next step only with late = "use". It runs again from the first tick
after the stall. Computation takes no time in the virtual model (begin = end = c_k).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping

import numpy as np

from testudo.agents.delivery import Delivery, Links
from testudo.agents.fate_table import FATES, FateTable
from testudo.agents.noise import Stream, model_rng
from testudo.model.attack_config import MAX_MS
from testudo.model.errors import CommandError
from testudo.model.messages import (
    AgentStep,
    AttackerSight,
    ClockName,
    Fate,
    PacketFate,
    SwitchModel,
    TuneModel,
)
from testudo.model.scenario import Scenario

ON_TIME, LATE, DROPPED, HELD = "on_time", "late", "dropped", "held"


@dataclasses.dataclass(frozen=True)
class Timing:
    """The schedule of a real-time run: period and deadline offset (ns), the late rule."""

    period_ns: int
    deadline_ns: int  # after the tick
    late: str
    steps: int

    @classmethod
    def of(cls, scenario: Scenario, *, speed: float = 1.0) -> Timing:
        """The schedule of `scenario`; `speed` X runs X times faster (period dt / X)."""
        return cls.with_period(scenario, round(scenario.run.dt * 1e9 / speed))

    @classmethod
    def with_period(cls, scenario: Scenario, period_ns: int) -> Timing:
        """The scenario's timing at another period.

        Args:
            scenario: gives the deadline (in periods), the late policy and the steps.
            period_ns: the tick period P, in nanoseconds.
        """
        return cls(period_ns, round(scenario.run.deadline * period_ns), scenario.run.late,
                   scenario.run.steps)  # fmt: skip

    def tick(self, k: int) -> int:
        """Tick k's time, k P, in nanoseconds from tick 0.

        Args:
            k: the step.
        """
        return k * self.period_ns

    def deadline(self, k: int) -> int:
        """Step k's deadline, k P + the deadline, in nanoseconds from tick 0.

        Args:
            k: the step.
        """
        return k * self.period_ns + self.deadline_ns

    @property
    def end_ns(self) -> int:
        """The end of the run: the tick after its last step."""
        return self.steps * self.period_ns


def start_on_my_clock(start_ns: int, sent_ns: int, received_ns: int, *, same_host: bool) -> int:
    """Tick 0 on this process's monotonic clock, from the clock role's word (testudo.model.
    messages.Tick: tick 0 at `start_ns` on its clock, which read `sent_ns` as it sent it) and
    when it came here. One host shares time.monotonic_ns(): tick 0 is `start_ns` itself.
    Across hosts the clocks differ by an unknown offset: tick 0 is then `start_ns - sent_ns`
    after the receipt, late by the tick's one-way latency, which no clock sync is needed to
    bound (each receiver judges fates relative to its own tick)."""
    return start_ns if same_host else received_ns + (start_ns - sent_ns)


def judge(arrival_ns: int | None, deadline_ns: int, *, dropped: bool = False) -> Fate:
    """The fate of one packet against its receiver's deadline (None: never arrived)."""
    if dropped:
        return DROPPED
    if arrival_ns is None:
        return HELD
    return ON_TIME if arrival_ns <= deadline_ns else LATE


def late_rate(fates: FateTable | Iterable[PacketFate]) -> float:
    """The share of the packets the attack let through that came late (or never: held), as
    testudo.analysis.timing counts it over every link.

    Args:
        fates: the fates, as columns (testudo.agents.fate_table) or messages.
    """
    code = FateTable.of(fates).fate
    passed = int(np.count_nonzero(code != FATES.index(DROPPED)))
    late = int(np.count_nonzero((code == FATES.index(LATE)) | (code == FATES.index(HELD))))
    return late / passed if passed else 0.0


def missed_steps(scenario: Scenario) -> dict[int, frozenset[int]]:
    """step -> the agents a stall keeps from running at it ([[attack.stall]])."""
    timing = Timing.of(scenario)
    out: dict[int, set[int]] = {}
    for s in scenario.attack.stall:
        until = timing.tick(s.step) + round(s.ms * 1e6)
        k = s.step
        while k < timing.steps and timing.tick(k) < until:
            out.setdefault(k, set()).add(s.agent)
            k += 1
    return {k: frozenset(v) for k, v in out.items()}


class LatencyDraw:
    """The latency of every edge's packet at each step (ns, [edge] in Links order): the sum of
    the active [[attack.latency]] models. One draw per model, edge and step whatever happens
    (stream LATENCY), so a drop, a stall or a model switched off never shifts the draws.

    Live (a process run's proxy): :meth:`command` switches a model on or off by its name
    (SwitchModel, for one receiver or all) or retunes it (TuneModel: ms, max_ms, mean_ms,
    sigma, checked as the file's keys are), from the next step drawn."""

    def __init__(self, scenario: Scenario, *, run: int = 0) -> None:
        self._links = Links.of(scenario)
        index = {p: e for e, p in enumerate(self._links.pairs)}
        self._models = []
        for m, cfg in enumerate(scenario.attack.latency):
            edges = [index[p] for p in cfg.edges]
            rngs = [model_rng(Stream.LATENCY, scenario.run.seed, run, m, p) for p in cfg.edges]
            self._models.append([cfg, edges, rngs, [True] * len(edges)])
        self.names = frozenset(cfg.name for cfg in scenario.attack.latency)

    def ms(self, k: int) -> np.ndarray:
        """Every link's latency at step k, in ms (0 where no latency model is on).

        Args:
            k: the step; every model draws once per link and step, on or off, so the streams stay
                aligned.

        Returns:
            [link] the latencies, in the order of the links given at construction.
        """
        out = np.zeros(len(self._links))
        for cfg, edges, rngs, on in self._models:
            for e, rng, live in zip(edges, rngs, on, strict=True):
                v = _draw(cfg, rng)
                if live and cfg.active(k):
                    out[e] += v
        return np.minimum(out, MAX_MS)  # a lognormal's tail: held past any run, in int64 ns

    def command(self, cmd: SwitchModel | TuneModel) -> SwitchModel | TuneModel:
        """Apply a live command to the latency model it names; CommandError for a bad one."""
        model = next(m for m in self._models if m[0].name == cmd.model)
        cfg = model[0]
        if isinstance(cmd, SwitchModel):
            hit = [cmd.target is None or r == cmd.target for _, r in cfg.edges]
            if not any(hit):
                raise CommandError(f"target: model {cmd.model} does not reach agent {cmd.target}")
            model[3] = [cmd.on if h else o for h, o in zip(hit, model[3], strict=True)]
            return cmd
        keys = {"ms": "fixed", "max_ms": "uniform", "mean_ms": None, "sigma": "lognormal"}
        values = {}
        for key, v in cmd.values.items():
            if key not in keys:
                raise CommandError(f"{key}: not a parameter of {cfg.name} (one of "
                                   f"{', '.join(keys)})")  # fmt: skip
            if keys[key] not in (None, cfg.distribution) or (
                key == "mean_ms" and cfg.distribution not in ("exponential", "lognormal")
            ):
                raise CommandError(f"{key}: not a parameter of a {cfg.distribution} latency")
            top = 10 if key == "sigma" else MAX_MS
            low_ok = isinstance(v, int | float) and (v > 0 if key == "mean_ms" else v >= 0)
            if not (low_ok and v <= top):
                raise CommandError(f"{key}: {v!r} is not a number in [0, "
                                   f"{10 if key == 'sigma' else MAX_MS:g}]")  # fmt: skip
            values[key] = float(v)
        model[0] = dataclasses.replace(cfg, **values)
        return cmd


def _draw(cfg, rng: np.random.Generator) -> float:
    """One latency in ms of a model (testudo.model.attack_config.LatencyModel)."""
    if cfg.distribution == "fixed":
        rng.random()  # one draw per step for every kind, so the stream's use never varies
        return cfg.ms
    if cfg.distribution == "uniform":
        return cfg.max_ms * rng.random()
    if cfg.distribution == "exponential":
        return cfg.mean_ms * rng.standard_exponential()
    mu = math.log(cfg.mean_ms) - cfg.sigma**2 / 2  # E[L] = exp(mu + sigma^2 / 2) = mean_ms
    return math.exp(mu + cfg.sigma * rng.standard_normal())


@dataclasses.dataclass(frozen=True)
class StepTiming:
    """What timing made of step k: per receiver the (sender, packet step) pairs of its inbox,
    the packet fates settled at this step and every agent's step record."""

    step: int
    use: Mapping[int, tuple[tuple[int, int], ...]]
    fates: tuple[PacketFate, ...]
    agents: tuple[AgentStep, ...]


@dataclasses.dataclass(frozen=True)
class Hops:
    """A packet's stamps between its put and its receipt (PacketFate's proxy_in_ns,
    proxy_out_ns, hold_ns), as the proxy's InboxBatch carries them."""

    proxy_in_ns: int | None = None
    proxy_out_ns: int | None = None
    hold_ns: int | None = None


NO_HOPS = Hops()


@dataclasses.dataclass
class _Pending:
    sender: int
    step: int
    sent: int
    arrival: int
    deadline: int
    hops: Hops = NO_HOPS


class ReceiverTiming:
    """One receiver's side of the timing model, on its own clock: the packets that reached it
    and are not used yet, what joins its inbox when it computes, and each packet's fate.

    A driver calls :meth:`arrive` for each packet that reaches the receiver (a process: when
    it comes; the virtual model: with its drawn arrival time, in advance) and :meth:`dropped`
    for each the attack dropped; :meth:`compute_ns` says when step k's computation is due,
    :meth:`close` takes the inbox at that moment, and :meth:`finish` settles the rest.
    """

    def __init__(self, receiver: int, senders: Iterable[int], timing: Timing,
                 clock: ClockName) -> None:  # fmt: skip
        self.receiver, self.timing, self.clock = receiver, timing, clock
        self._senders = frozenset(senders)
        self._pending: list[_Pending] = []

    def arrive(
        self, sender: int, step: int, sent_ns: int, arrival_ns: int, hops: Hops = NO_HOPS
    ) -> None:
        """Note a packet that reaches this receiver (its fate is settled later).

        Args:
            sender: the sending agent.
            step: the packet's step.
            sent_ns: when it was sent, in ns of the run's clock.
            arrival_ns: when it arrives, in ns of the run's clock.
            hops: its stamps on the way, kept on its fate.
        """
        self._pending.append(_Pending(sender, step, sent_ns, arrival_ns,
                                      self.timing.deadline(step), hops))  # fmt: skip

    def dropped(self, sender: int, step: int, sent_ns: int) -> PacketFate:
        """The fate of a packet the attack dropped on its way to this receiver.

        Args:
            sender: the sending agent.
            step: the packet's step.
            sent_ns: when it was sent, in ns of the run's clock.
        """
        return PacketFate(step, sender, self.receiver, DROPPED, sent_ns,
                          self.timing.deadline(step), self.clock)  # fmt: skip

    def compute_ns(self, k: int) -> int:
        """c_k: the arrival of the last in-neighbour's packet of step k if all came by the
        deadline D_k, else D_k."""
        D = self.timing.deadline(k)
        mine = {p.sender: p.arrival for p in self._pending if p.step == k and p.arrival <= D}
        return max(mine.values()) if mine.keys() >= self._senders else D

    def close(
        self, k: int, at_ns: int, *, running: bool = True
    ) -> tuple[tuple[tuple[int, int], ...], tuple[PacketFate, ...]]:
        """Step k computed at `at_ns` (running False: the receiver missed it): the (sender,
        step) pairs of its inbox, and the fates this settles. Its own packets of step k that
        came by the deadline are in; with late = "use" so is every older one that came by
        `at_ns`; with late = "drop" the rest of step k and before is never used."""
        tm = self.timing
        D = tm.deadline(k)
        keep, got, fates = [], [], []
        for p in self._pending:
            own = p.step == k and p.arrival <= min(D, at_ns)
            older = tm.late == "use" and p.step < k and p.arrival <= at_ns
            if running and (own or older):
                got.append((p.sender, p.step))
                fates.append(self._fate(p, used=k))
            elif (tm.late == "drop" and p.step <= k) or p.arrival > tm.end_ns:
                fates.append(self._fate(p, used=None))  # never used
            else:
                keep.append(p)
        self._pending = keep
        return tuple(got), tuple(fates)

    def finish(self) -> tuple[PacketFate, ...]:
        """The fates of the packets still pending when the run ended (never used)."""
        out = tuple(self._fate(p, used=None) for p in self._pending)
        self._pending = []
        return out

    def _fate(self, p: _Pending, *, used: int | None) -> PacketFate:
        arrived = p.arrival <= self.timing.end_ns
        h = p.hops
        return PacketFate(
            p.step, p.sender, self.receiver, judge(p.arrival if arrived else None, p.deadline),
            p.sent, p.deadline, self.clock, p.arrival if arrived else None, used,
            h.proxy_in_ns, h.proxy_out_ns, h.hold_ns,
        )  # fmt: skip


class VirtualTiming:
    """Real time in virtual time: latencies and stalls drawn with the seeded streams, each
    receiver's side decided by :class:`ReceiverTiming` (as a process's will be).

    Its record (PacketFate, AgentStep on the "virtual" clock) has the format of a process
    run's; there is no transport in it: without a latency attack every packet is on time.
    """

    clock: ClockName = "virtual"
    sights: tuple[AttackerSight, ...] = ()  # no order of arrival: plug-ins see every packet

    def __init__(self, scenario: Scenario, *, run: int = 0) -> None:
        self.timing = Timing.of(scenario)
        self._links = Links.of(scenario)
        self._draw = LatencyDraw(scenario, run=run)
        self._missed = missed_steps(scenario)
        self._agents = scenario.agent_ids
        self._receivers = {
            i: ReceiverTiming(i, [s for s, _ in scenario.in_neighbours(i)], self.timing,
                              self.clock)
            for i in self._agents[1:]
        }  # fmt: skip

    def missed(self, k: int) -> frozenset[int]:
        """The agents that miss step k (frozen past its tick by a stall).

        Args:
            k: the step.
        """
        return self._missed.get(k, frozenset())

    def step(self, k: int, offered: Mapping[int, Delivery], tau: np.ndarray | None) -> StepTiming:
        """Step k: `offered[i]` is what the attack let through to receiver i (its packets of
        step k, testudo.agents.delivery.inbox); `tau` the delay models' steps per edge."""
        tm = self.timing
        t, missed = tm.tick(k), self.missed(k)
        lat_ns = np.round(self._draw.ms(k) * 1e6).astype(np.int64)
        if tau is not None:
            lat_ns = lat_ns + np.asarray(tau, dtype=np.int64) * tm.period_ns
        fates: list[PacketFate] = []
        use: dict[int, tuple[tuple[int, int], ...]] = {}
        lead = 0 not in missed
        steps = [AgentStep(k, 0, t, self.clock, t if lead else None, t if lead else None,
                           not lead, not lead)]  # fmt: skip
        for i, rt in self._receivers.items():
            b = offered[i]
            sl = self._links.into(i)
            edge = {int(s): e for e, s in enumerate(self._links.sender[sl], start=sl.start)}
            fates.extend(rt.dropped(s, k, t) for s in b.dropped)
            for p in b.delivered:
                rt.arrive(p.sender, k, t, t + int(lat_ns[edge[p.sender]]))
            c = rt.compute_ns(k)
            use[i], settled = rt.close(k, c, running=i not in missed)
            fates.extend(settled)
            if i in missed:
                steps.append(AgentStep(k, i, t, self.clock, missed=True, overrun=True))
            else:
                steps.append(AgentStep(k, i, t, self.clock, c, c, overrun=c > tm.tick(k + 1)))
        return StepTiming(k, use, tuple(fates), tuple(steps))

    def finish(self) -> tuple[PacketFate, ...]:
        """The fates of the packets still pending when the run ended (never used)."""
        return tuple(f for rt in self._receivers.values() for f in rt.finish())
