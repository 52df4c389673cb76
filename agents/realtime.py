"""The in-process real-time loop: every agent's core, the attack model and a timing source.

The same cores as the lockstep simulator (testudo.agents.simulate), in the same order per
step, with the timing model between the network and the controllers (testudo.agents.timing):

1. the agents that run at step k sense and send (AgentCore.sense); a stalled one misses the
   step (AgentCore.miss);
2. the attack decides the step (AttackModel.decide) and delivery.inbox gives each receiver
   what the attack let through;
3. the timing source says which packets each receiver's inbox holds at its deadline: the
   virtual-time model (VirtualTiming, drawn with the seeded streams) or a record's fates
   (RecordedTiming). With the same fates both give the same states, bit for bit;
4. each running follower computes u(k) from its inbox (AgentCore.act: an older packet is
   predicted forward by its true age with (7)); then every plant advances.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Protocol

from testudo.agents.core import AgentCore
from testudo.agents.delivery import Delivery, Links, inbox
from testudo.agents.dos import AttackDecision, AttackModel
from testudo.agents.plugin_attack import proxy_problem
from testudo.agents.plugin_sight import ReplayedSight
from testudo.agents.simulate import TrajectoryBuffer
from testudo.agents.timing import StepTiming, VirtualTiming
from testudo.agents.trajectory import Trajectory
from testudo.model.errors import RunFileError, ScenarioError
from testudo.model.messages import AttackerSight, Packet, PacketFate, State
from testudo.model.scenario import Scenario


class TimingSource(Protocol):
    """What the loop needs of a timing source (testudo.agents.timing)."""

    def missed(self, k: int) -> frozenset[int]:
        """The agents that miss step k (frozen past its tick)."""
        ...

    def step(self, k: int, offered, tau) -> StepTiming:
        """Step k's timing: what each receiver uses of what was `offered`, and the fates.

        Args:
            k: the step.
            offered: {receiver: what the attack let through to it at step k}.
            tau: the delay models' steps per edge, or None.
        """
        ...

    def finish(self) -> tuple[PacketFate, ...]:
        """The fates of the packets still in flight after the last step."""
        ...

    sights: tuple[AttackerSight, ...]  # what the plug-ins saw (empty: every packet, x(k))


@dataclasses.dataclass(frozen=True)
class RealtimeStep:
    """Everything that happened at one step, for a recorder (testudo.network.simulated).

    `offered`: per receiver what the attack let through (the proxy's view); `inboxes`: what
    each running follower used (Delivery.delivered, packets of this step or older ones).
    """

    step: int
    packets: dict[int, Packet]
    decision: AttackDecision
    offered: tuple[Delivery[Packet], ...]
    inboxes: tuple[Delivery[Packet], ...]
    states: tuple[State, ...]
    timing: StepTiming


RealtimeHook = Callable[[RealtimeStep], None]


def run_realtime(
    scenario: Scenario,
    timing: TimingSource | None = None,
    *,
    run: int = 0,
    on_step: RealtimeHook | None = None,
    on_finish: Callable[[tuple[PacketFate, ...]], None] | None = None,
) -> Trajectory:
    """One real-time run of `scenario` in process (absolute frame), Monte Carlo index `run`.

    `timing`: the source of the fates; None: the virtual-time model of the scenario's
    latency and stall attacks (testudo.agents.timing.VirtualTiming).
    """
    why = proxy_problem(scenario, realtime=True)  # what the real-time proxy cannot host
    if why is not None:
        raise ScenarioError(why)
    timing = VirtualTiming(scenario, run=run) if timing is None else timing
    T, n_agents = scenario.run.steps, len(scenario.agents)
    dyn = scenario.dynamics
    cores = [AgentCore(scenario, i, run=run) for i in scenario.agent_ids]
    attack = AttackModel(scenario, run=run)
    links = Links.of(scenario)
    sight = ReplayedSight(scenario, timing.sights)  # what the plug-in attackers are shown
    buf = TrajectoryBuffer(T, n_agents, dyn.n, dyn.m)
    # (receiver, sender, step) -> the packet as delivered to that receiver (after deception)
    content: dict[tuple[int, int, int], Packet] = {}
    for k in range(T):
        missed = timing.missed(k)
        packets = {c.id: c.sense() for c in cores if c.id not in missed}
        frozen = {c.id: c.miss() for c in cores if c.id in missed}
        shown, truth = sight.view(k, packets, buf.x, cores)
        decision = attack.decide(k, shown, truth)
        offered = tuple(inbox(links, c.id, packets, decision) for c in cores[1:])
        for b in offered:  # every packet sent to b.receiver, as the attack let it through
            for s, _ in cores[b.receiver].neighbours:
                if s in packets:
                    content[(b.receiver, s, k)] = packets[s]
            for p in b.delivered:  # after a deception
                content[(b.receiver, p.sender, k)] = p
        st = timing.step(k, {b.receiver: b for b in offered}, decision.tau)
        for f in st.fates:
            if f.used is None:
                content.pop((f.receiver, f.sender, f.step), None)
        records = [frozen[0] if 0 in frozen else cores[0].act()]
        used = []
        for c, b in zip(cores[1:], offered, strict=True):
            if c.id in frozen:
                records.append(frozen[c.id])
                used.append(Delivery(c.id, (), b.dropped, b.missing, b.drops, (), b.sent))
                continue
            got = tuple(_take(content, c.id, s, j) for s, j in st.use.get(c.id, ()))
            records.append(c.act(got))
            used.append(Delivery(c.id, got, b.dropped, b.missing, b.drops, (), b.sent,
                                 b.deceived))  # fmt: skip
        for c in cores:
            c.advance()
        buf.store(k, records, decision.attacked, offered)
        if on_step is not None:
            on_step(RealtimeStep(k, packets, decision, offered, tuple(used), tuple(records), st))
    left = timing.finish()
    if on_finish is not None:
        on_finish(left)
    return buf.trajectory()


def _take(content: dict, receiver: int, sender: int, step: int) -> Packet:
    try:
        return content.pop((receiver, sender, step))
    except KeyError:
        raise RunFileError(
            f"fates: receiver {receiver} uses the packet of step {step} from {sender}, which "
            "was never sent (the sender missed that step): not a record of this scenario?"
        ) from None
