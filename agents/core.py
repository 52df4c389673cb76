"""One agent, transport-free: the delayed plant (1), the transformation (3)-(5), the observer
(6), and for followers the predictor (7)-(8) and the protocol (9).

Every driver (the in-process simulator, a Zenoh agent process, a packed process of many
agents) calls the same three methods per step k, in the order the paper's timing fixes:

1. :meth:`AgentCore.sense`   measure y(k) (k >= h2), form y~(k), update -> x^(k|k); returns the
   packet {k, x^(k|k), u(k-1)} to send (testudo.model.messages.Packet);
2. :meth:`AgentCore.act`     take the packets the network delivered for step k, predict the
   missing neighbours, ask the follower's controller for u(k) (testudo.model.controller: an
   Observation in, u out; the paper's (9), testudo.agents.protocol.PaperProtocol, unless the
   scenario names another); returns the state record {x, z, x^, u} (testudo.model.messages.State);
3. :meth:`AgentCore.advance` filter predict with B_bar u(k); the plant applies u(k-h1).

In real time a step the agent's process missed (a stall) is :meth:`AgentCore.miss` in place
of 1-2, then :meth:`AgentCore.advance` (testudo.agents.timing).

With a :class:`testudo.agents.frame.LeaderFrame` the core keeps its numbers relative to the
leader's true state (exact; an in-process driver's choice, never a process's).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Collection, Iterable

import numpy as np

from testudo.agents.detector import Chi2Detector, ResidualModel
from testudo.agents.frame import LeaderFrame
from testudo.agents.noise import controller_seed, noise_rng, restart_rng, sqrt_factor
from testudo.agents.observer import Observer
from testudo.agents.predictor import NeighbourPredictor
from testudo.agents.protocol import PaperProtocol, consensus_input
from testudo.agents.transform import DelayFreeTransform
from testudo.model.controller import (
    ControllerContext,
    NeighbourView,
    Observation,
    build_controller,
    checked_control,
)
from testudo.model.messages import Packet, State, vector
from testudo.model.scenario import Scenario


class AgentCore:
    """Agent `agent_id` of `scenario` in Monte Carlo run `run` (0 for a single run)."""

    def __init__(
        self, scenario: Scenario, agent_id: int, *, run: int = 0, frame: LeaderFrame | None = None
    ) -> None:
        self.scenario = scenario
        self._frame = frame
        self.id = agent_id
        dyn = scenario.dynamics
        spec = scenario.agents[agent_id]
        self._dyn = dyn
        self.transform = DelayFreeTransform(dyn)
        self._rng = noise_rng(scenario.run.seed, run, agent_id)
        self._Fq, self._Fr = sqrt_factor(dyn.Q), sqrt_factor(dyn.R)
        # x(k), x(k-1), ..., x(k-h2): the output delay reads the oldest.
        x0 = np.array(spec.x0) if frame is None else spec.x0 - frame.leader_x0
        self._x_hist: deque[np.ndarray] = deque([x0], maxlen=dyn.h2 + 1)
        # u(k-1), u(k-2), ..., u(k-h): zero before k = 0 (1).
        zero_u = np.zeros(dyn.m)
        self._u_hist: deque[np.ndarray] = deque(
            [zero_u] * max(self.transform.h, 1), maxlen=max(self.transform.h, 1)
        )
        self.observer = Observer(
            dyn, self.transform.B_bar, self.transform.C_bar, spec.x0 if frame is None else x0
        )
        self._gain = spec.gain
        self._offset = spec.offset
        # The feed-forward u_0 of (9) cancels in the leader frame.
        self._u0 = _ro(scenario.leader_input if frame is None else np.zeros(dyn.m))
        self._neighbours = scenario.in_neighbours(agent_id)
        self._offsets = {a.id: a.offset for a in scenario.agents}
        self.predictor = NeighbourPredictor(
            dyn.A,
            self.transform.B_bar,
            scenario.leader_input,
            scenario.compensation,
            shift=None if frame is None else frame.predictor_shift(scenario.compensation),
        )
        # [protocol] detector: absolute coordinates only (its test is of the packets as sent)
        self.detector = None
        if scenario.detector.kind == "chi2" and agent_id != 0:
            if frame is not None:
                raise ValueError("the chi-square detector runs in absolute coordinates only")
            self.detector = Chi2Detector(ResidualModel.of(scenario), scenario.leader_input)
        self.step = 0
        self._z_sum: tuple[int, np.ndarray] | None = None  # (step, (3)'s input sum), by sense
        self._u = zero_u
        self.controller = None if self.is_leader else self._make_controller(run)
        # (9) itself: u(k) without building the controller's Observation (_protocol_input)
        self._builtin = type(self.controller) is PaperProtocol

    def _make_controller(self, run: int):
        """The follower's controller, built once (the leader keeps its own input u_0)."""
        sc, dyn = self.scenario, self._dyn
        spec = sc.controller
        if spec is not None and self._frame is not None:
            raise ValueError(
                f"the leader frame is exact only for the built-in protocol (9), not for "
                f"{spec.name}: run it in the absolute frame"
            )
        ctx = ControllerContext(
            agent=self.id,
            scenario=sc,
            A=dyn.A,
            B=dyn.B,
            B_bar=_ro(self.transform.B_bar),
            C_bar=_ro(self.transform.C_bar),
            gain=self._gain,
            offset=self._offset,
            neighbours=self._neighbours,
            leader_input=self._u0,
            dt=sc.run.dt,
            run=run,
            seed=controller_seed(sc.run.seed, run, self.id),
        )
        if spec is None:
            return build_controller(PaperProtocol, {}, ctx)
        return build_controller(spec.cls, spec.kwargs, ctx)

    @property
    def is_leader(self) -> bool:
        """Whether this is agent 0, the leader."""
        return self.id == 0

    @property
    def neighbours(self) -> tuple[tuple[int, float], ...]:
        """((sender, weight a_ij), ...): the in-neighbours of this agent."""
        return self._neighbours

    @property
    def x(self) -> np.ndarray:
        """[n] the plant's true state x_i(k)."""
        return self._x_hist[0]

    def z(self) -> np.ndarray:
        """The delay-free state (3) at the current step."""
        cached = self._z_sum
        if cached is not None and cached[0] == self.step:  # sense summed it (same inputs)
            return self.x + cached[1]
        return self.transform.z(self.x, self._u_hist)

    def sense(self) -> Packet:
        """Steps 1-2 of the timing: measure, update the filter, return the packet to send."""
        k, dyn = self.step, self._dyn
        v = self._Fr @ self._rng.standard_normal(dyn.l)  # drawn every step: streams stay aligned
        if k >= dyn.h2:
            y = dyn.C @ self._x_hist[-1] + v  # x(k-h2): the deque is full from k = h2 on
            # (4)'s sum, and on the way (3)'s for this step's state record
            first, total = self.transform.input_sums(self._u_hist)
            self._z_sum = (k, first)
            y_tilde = y + self.transform.C_bar @ total
            if self._frame is not None and dyn.h2 > 0:
                y_tilde = y_tilde - self._frame.measurement_shift(k)
            self.observer.update(y_tilde)
        return Packet(k, self.id, self.observer._x[:, 0].tolist(), self._u_hist[0].tolist())

    def act(self, delivered: Iterable[Packet] = (), lost: Collection[int] = ()) -> State:
        """Steps 3-4: the packets delivered at this step in, u(k) by (9) out.

        With delay models a packet may be of an earlier step, and one sender may have several:
        the newest is kept, and predicted forward by its age with (7); one older than a packet
        already used is ignored (so jitter reorders nothing). `lost`: neighbours the network
        reports gone for good (a dead process): left out of (9) instead of predicted by (7).
        """
        return self.record(self.decide(delivered, lost))

    def decide(self, delivered: Iterable[Packet] = (), lost: Collection[int] = ()) -> list:
        """The first half of :meth:`act`: u(k), kept for :meth:`advance`; returns the
        detector's verdicts (agents/packed.py makes the state records of many at once)."""
        if self.is_leader:
            self._u = np.array(self._u0)
            return []
        verdicts: list = []
        self.control(self.take(delivered, verdicts), lost)
        return verdicts

    def take(self, delivered: Iterable[Packet], verdicts: list) -> set[int]:
        """The packets delivered at this step into the predictor (7)-(8), the newest of each
        sender, newer than the one used before; the detector's verdicts go to `verdicts`.
        Returns the senders whose packet was taken."""
        k = self.step
        newest: dict[int, Packet] = {}
        for pkt in delivered:
            if pkt.step <= k and (pkt.sender not in newest or pkt.step > newest[pkt.sender].step):
                newest[pkt.sender] = pkt
        fresh = set()
        for sender, pkt in sorted(newest.items()):
            if self.predictor.newer(sender, pkt.step):
                if self.detector is not None:  # a rejected packet counts as not delivered
                    verdicts.append(self.detector.test(pkt))
                    if not verdicts[-1].accepted:
                        continue
                u_prev = vector(pkt.u_prev)
                if self._frame is not None and pkt.step >= 1:  # "hold": u(s-1) = u' + u_0
                    u_prev = u_prev + self.scenario.leader_input
                self.predictor.receive(sender, pkt.step, vector(pkt.x_hat), u_prev)
                fresh.add(sender)
        return fresh

    def control(self, fresh: Collection[int], lost: Collection[int] = ()) -> None:
        """u(k) from the follower's controller, on what the predictor holds now (`fresh`:
        the senders heard at this step, `lost`: those gone for good)."""
        k = self.step
        if self._builtin and self._protocol_input(k, lost):
            return
        x_hat = self.observer.x_hat
        views = []
        for sender, weight in self._neighbours:
            gone = sender in lost
            # a lost neighbour is not predicted (it is left out of (9) for good)
            est = None if gone else self.predictor.estimate(sender, k)
            views.append(
                NeighbourView(
                    sender,
                    weight,
                    self._offsets[sender],
                    None if est is None else _ro_view(est),
                    self.predictor.staleness(sender, k),
                    sender in fresh and not gone,
                    gone,
                )
            )
        obs = Observation(k, _ro_view(x_hat), self._u0, tuple(views))
        self._u = checked_control(self.controller, obs, self.id, self._dyn.m)

    def _protocol_input(self, k: int, lost: Collection[int]) -> bool:
        """u(k) of the built-in protocol (9) without its Observation: consensus_input on the
        terms PaperProtocol.control would pass, and checked_control's copy (so the same
        bits); False (nothing kept) when some u is not finite: checked_control then judges
        it, with its message."""
        terms = []
        for sender, weight in self._neighbours:
            est = None if sender in lost else self.predictor.estimate(sender, k)
            if est is not None:
                terms.append((weight, est, self._offsets[sender]))
        x_hat = self.observer._x[:, 0]
        u = np.array(consensus_input(self._gain, x_hat, self._offset, terms, self._u0), float)
        if not all(map(math.isfinite, u.tolist())):
            return False
        self._u = u
        return True

    def record(self, verdicts: list) -> State:
        """The second half of :meth:`act`: the state record {x, z, x^, u} of this step."""
        return State(
            self.step, self.id, self.x.tolist(), self.z().tolist(),
            self.observer._x[:, 0].tolist(), self._u.tolist(), verdicts,
        )  # fmt: skip

    def miss(self) -> State:
        """Steps 1-4 of a step the agent's process missed (frozen; real time, docs/realtime.md):
        v(k) is drawn (the streams stay aligned) but no measurement is taken, so the filter
        only predicts; nothing is sent; u(k) = u(k-1), the last input held. The plant still
        advances with :meth:`advance`."""
        self._rng.standard_normal(self._dyn.l)  # the measurement that was not taken
        self._u = self._u_hist[0]
        x_hat = self.observer.x_hat
        return State(
            self.step, self.id, self.x.tolist(), self.z().tolist(), x_hat.tolist(),
            self._u.tolist(),
        )  # fmt: skip

    def advance(self) -> None:
        """Step 5: filter predict with B_bar u(k); x(k+1) = A x(k) + B u(k-h1) + w(k)."""
        dyn = self._dyn
        w = self._Fq @ self._rng.standard_normal(dyn.n)
        self.observer.predict(self._u)
        applied = self._u if dyn.h1 == 0 else self._u_hist[dyn.h1 - 1]  # u(k-h1)
        x_next = dyn.A @ self.x + dyn.B @ applied + w
        if self._frame is not None:  # the origin moves with the leader's own w_0(k)
            w0 = self._frame.w0(self.step)
            self.observer.shift(w0)
            x_next = x_next - w0
        self._u_hist.appendleft(self._u)
        self._x_hist.appendleft(x_next)
        self.step += 1

    def restore(self, record: State, step: int) -> None:
        """Rejoin at `step` from a state record of an earlier step (a restart).

        Approximate by design: the plant resumes from the recorded x (as if frozen meanwhile),
        the delay lines hold x and u, the filter restarts from x^ with P0, the noise comes
        from a fresh stream (seed, run, agent, step), and the predictor has heard nobody yet.
        """
        dyn = self._dyn
        x, u = vector(record.x), vector(record.u)
        self._x_hist = deque([x] * (dyn.h2 + 1), maxlen=dyn.h2 + 1)
        h = max(self.transform.h, 1)
        self._u_hist = deque([u] * h, maxlen=h)
        self.observer = Observer(
            dyn, self.transform.B_bar, self.transform.C_bar, vector(record.x_hat)
        )
        self._rng = restart_rng(self.scenario.run.seed, self.id, step)
        self._u = u
        self._z_sum = None
        self.step = step


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _ro_view(a: np.ndarray) -> np.ndarray:
    """A read-only view: a controller cannot write into the filter's or predictor's arrays."""
    v = a.view()
    v.flags.writeable = False
    return v
