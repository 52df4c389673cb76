"""What a plug-in attacker sees in real time (sees = "packets" or "truth"), and its replay.

The real-time proxy (network/proxy_realtime.py) decides a packet's fate as soon as it takes it
and forwards it at once: it never waits for a step's other packets. So the attack of step k
(every model and plug-in, in step order) is decided when the proxy takes step k's first packet,
and a plug-in is shown what had crossed the proxy by then:

- `packets`: the packets of step k the proxy had taken: that first packet, and, from a packed
  agent process, those of its batch taken before it (the packets on the plug-in's links only,
  as in lockstep). A step whose every packet is late is decided when a later step's packet
  comes: its plug-ins see none.
- `truth`: per agent the newest true state x(s) the proxy had received on the agents' state
  batches (s < k as a rule: an agent puts its state of step k after its packet, and a
  follower's needs the step's inbox; only the leader's state of step k can come first, s = k;
  NaN and step -1 before the first), in AttackView.truth and AttackView.truth_step. A step
  decided late, after some agent's states of later steps came (a loaded machine), is shown the
  newest state of a step s <= k all the same: the proxy keeps each agent's last HISTORY states.
  This is what a network element that also taps the agents' state stream can know; it is
  still an omniscient bound.

Each step's sight goes on the record (messages.AttackerSight, names.attacker_sight), and
`simulate --fates` (testudo.agents.realtime) shows the plug-ins the same packets and states
from the replayed run, so that a real-time record replays bit for bit. Without a record
(`simulate --realtime`, virtual time: there is no order of arrival) a plug-in sees every packet
of step k and x(k), as in lockstep.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from testudo.agents.plugin_attack import TrueStates
from testudo.model.errors import RunFileError
from testudo.model.messages import AttackerSight, Packet, State
from testudo.model.scenario import Scenario

HISTORY = 64  # states kept per agent: a step decided this many steps late sees none (-1, NaN)


def _seeing(sc: Scenario) -> tuple[bool, bool]:
    """(some plug-in sees packets or truth, some plug-in sees truth)."""
    kinds = {p.sees for p in sc.attack.plugin}
    return bool(kinds - {"nothing"}), "truth" in kinds


class RealtimeSight:
    """The real-time proxy's side: the newest true states it received, and each step's view.

    Attributes:
        packets: some plug-in sees packets (or truth): the proxy records each step's sight.
        truth: some plug-in sees truth: the proxy takes the agents' state batches.
    """

    def __init__(self, sc: Scenario) -> None:
        self.packets, self.truth = _seeing(sc)
        self._ids = tuple(sc.agent_ids)
        self._n = sc.dynamics.n
        self._kept: list[deque[tuple[int, np.ndarray]]] = [deque(maxlen=HISTORY) for _ in self._ids]

    def states(self, states: Iterable[State]) -> None:
        """Keep each agent's newest true states from a state batch (an older one is ignored).

        Args:
            states: the batch's records.
        """
        for s in states:
            i = s.agent
            if 0 <= i < len(self._ids):
                kept = self._kept[i]
                if not kept or s.step > kept[-1][0]:
                    kept.append((s.step, np.array(s.x, dtype=float)))

    def _truth(self, k: int) -> TrueStates:
        """Per agent the newest kept state of a step s <= k (NaN and -1 without one)."""
        x = np.full((len(self._ids), self._n), np.nan)
        step = np.full(len(self._ids), -1, dtype=np.int64)
        for i, kept in enumerate(self._kept):
            for s, xs in reversed(kept):
                if s <= k:
                    x[i], step[i] = xs, s
                    break
        return TrueStates(x, step)

    def view(
        self, k: int, pending: Mapping[int, Packet] | None
    ) -> tuple[Mapping[int, Packet] | None, TrueStates | None, AttackerSight | None]:
        """What the plug-ins are shown when step k is decided, and its record.

        Args:
            k: the step being decided.
            pending: sender -> its packet of step k the proxy has taken so far (None: none).

        Returns:
            (packets, true states, the AttackerSight to record); all None when no plug-in sees.
        """
        if not self.packets:
            return None, None, None
        got = dict(pending or {})
        truth = self._truth(k) if self.truth else None
        steps = None if truth is None else truth.step.tolist()
        return got, truth, AttackerSight(k, sorted(got), steps)


class ReplayedSight:
    """The record's sights shown again by the in-process real-time loop (`simulate --fates`).

    Args:
        sc: the scenario.
        sights: the record's AttackerSight messages; None or empty: the virtual-time view
            (every packet of the step and x(k)).
    """

    def __init__(self, sc: Scenario, sights: Iterable[AttackerSight] | None = None) -> None:
        self.packets, self.truth = _seeing(sc)
        self._by = {s.step: s for s in sights or ()}

    def view(
        self, k: int, packets: Mapping[int, Packet], history: np.ndarray, now: Sequence
    ) -> tuple[Mapping[int, Packet] | None, TrueStates | np.ndarray | None]:
        """Step k's packets and true states as the proxy showed them.

        Args:
            k: the step.
            packets: sender -> its packet of step k in the replayed run.
            history: [step, agent, n] the replayed true states, rows 0..k-1 filled.
            now: the agents' cores, in id order (their `x` is x(k)).

        Returns:
            (packets, true states) for AttackModel.decide; RunFileError when the record
            misses the step's sight or names a packet the replay has not.
        """
        if not self.packets:
            return None, None
        if not self._by:
            return packets, (np.array([c.x for c in now]) if self.truth else None)
        s = self._by.get(k)
        if s is None:
            raise RunFileError(f"fates: the record has no attacker sight of step {k}")
        gone = [j for j in s.senders if j not in packets]
        if gone:
            raise RunFileError(
                f"fates: the plug-in saw the packet of step {k} from {gone[0]}, which the "
                "replay never sent: not a record of this scenario?"
            )
        seen = {j: packets[j] for j in s.senders}
        if not self.truth:
            return seen, None
        if s.truth is None or len(s.truth) != len(now):
            raise RunFileError(f"fates: the attacker sight of step {k} has no true states")
        x = np.full((len(now), history.shape[-1]), np.nan)
        for i, at in enumerate(s.truth):
            if at > k:
                raise RunFileError(f"fates: step {k}'s sight has agent {i}'s state of step {at}")
            if at >= 0:
                x[i] = now[i].x if at == k else history[at, i]
        return seen, TrueStates(x, np.array(s.truth, dtype=np.int64))
