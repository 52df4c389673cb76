"""The in-process simulator: every agent's core and the attack model, driven in one loop.

This is the reference path. It runs the very code the Zenoh agent processes run
(:class:`testudo.agents.core.AgentCore`, :class:`testudo.agents.dos.AttackModel`, delivery by
:func:`testudo.agents.delivery.inbox`), in the same order, so `testudo run` and
`testudo simulate --runs 1` give the same states, bit for bit (tests/test_runtime.py).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Literal

import numpy as np

from testudo.agents.core import AgentCore
from testudo.agents.delivery import Delivery, Links, Transit
from testudo.agents.dos import AttackDecision, AttackModel
from testudo.agents.frame import LeaderFrame
from testudo.agents.trajectory import Trajectory
from testudo.model.messages import Packet, State
from testudo.model.scenario import Scenario


class TrajectoryBuffer:
    """A run's arrays filled step by step, for every driver of the agent cores in process."""

    def __init__(self, steps: int, n_agents: int, n: int, m: int) -> None:
        self.x = np.empty((steps, n_agents, n))
        self.z, self.x_hat = np.empty_like(self.x), np.empty_like(self.x)
        self.u = np.empty((steps, n_agents, m))
        self.attacked = np.zeros((steps, n_agents), dtype=bool)
        self.sent, self.dropped = np.zeros(steps, dtype=int), np.zeros(steps, dtype=int)

    def store(self, k: int, records, attacked, boxes) -> None:
        """Step k: the agents' state records, the attacked receivers, the followers' inboxes."""
        for r in records:
            i = r.agent
            self.x[k, i], self.z[k, i], self.x_hat[k, i], self.u[k, i] = r.x, r.z, r.x_hat, r.u
        self.attacked[k, list(attacked)] = True
        self.sent[k] = sum(b.sent for b in boxes)
        self.dropped[k] = sum(len(b.dropped) for b in boxes)

    def trajectory(self) -> Trajectory:
        """The run so far as a Trajectory (read-only views of the buffer's arrays, no copy)."""
        return Trajectory(x=self.x, z=self.z, x_hat=self.x_hat, u=self.u, attacked=self.attacked,
                          dropped=self.dropped, sent=self.sent)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class StepRecord:
    """Everything that happened at one step, for a recorder (testudo.network.simulated)."""

    step: int
    packets: dict[int, Packet]
    decision: AttackDecision
    inboxes: tuple[Delivery[Packet], ...]
    states: tuple[State, ...]
    in_flight: int = 0


StepHook = Callable[[StepRecord], None]


def run_once(
    scenario: Scenario,
    *,
    run: int = 0,
    on_step: StepHook | None = None,
    frame: Literal["absolute", "leader"] = "absolute",
) -> Trajectory:
    """One closed-loop run of `scenario` (its steps and seed), Monte Carlo index `run`.

    frame "leader": x, z, x^ relative to the leader's true z_0 (x to x_0), u to u_0
    (testudo.agents.frame); exact, and free of the float64 horizon of an unstable A.
    """
    if frame not in ("absolute", "leader"):
        raise ValueError(f"frame: {frame!r} is not one of absolute, leader")
    T, n_agents = scenario.run.steps, len(scenario.agents)
    dyn = scenario.dynamics
    shared = LeaderFrame(scenario, run=run) if frame == "leader" else None
    cores = [AgentCore(scenario, i, run=run, frame=shared) for i in scenario.agent_ids]
    attack = AttackModel(scenario, run=run)
    links = Links.of(scenario)
    buf = TrajectoryBuffer(T, n_agents, dyn.n, dyn.m)
    transit: Transit[Packet] = Transit(links)
    plugins = attack.plugins  # users' attackers may see the packets and the true states
    for k in range(T):
        packets = {c.id: c.sense() for c in cores}
        if plugins is None:
            decision = attack.decide(k)
        else:
            truth = np.array([c.x for c in cores]) if plugins.sees_truth else None
            decision = attack.decide(k, packets, truth)
        boxes = tuple(transit.inbox(c.id, packets, decision, _step_of) for c in cores[1:])
        records = [cores[0].act()]
        for c, b in zip(cores[1:], boxes, strict=True):
            records.append(c.act(b.delivered))
        for c in cores:
            c.advance()
        buf.store(k, records, decision.attacked, boxes)
        if on_step is not None:
            on_step(StepRecord(k, packets, decision, boxes, tuple(records), transit.in_flight))
    return buf.trajectory()


def _step_of(p: Packet) -> int:
    return p.step
