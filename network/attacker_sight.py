"""The real-time proxy's channel for plug-in attackers that see: what it shows them, on the record.

testudo.agents.plugin_sight says what a plug-in sees in real time (the packets of step k taken
before the step was decided; the newest true states received). This module is its wire: the
agents' state batches taken in (only when a plug-in sees "truth": names.states, which the
proxy's access rules let it read), and each step's sight put on names.attacker_sight for the
recorder, so that `simulate --fates` shows the plug-ins the same. Nothing here runs when no
plug-in sees anything.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import zenoh

from testudo.agents.plugin_attack import TrueStates
from testudo.agents.plugin_sight import RealtimeSight
from testudo.logformat import names
from testudo.model.errors import MessageError
from testudo.model.messages import Packet, StateBatch, decode, encode
from testudo.model.scenario import Scenario
from testudo.network.session import reliable_publisher


class SightChannel:
    """The sight of one real-time proxy's plug-in attackers.

    Args:
        session: the proxy's session.
        run_id: the run.
        sc: the scenario.
        put: where a state batch's (kind, key, payload) goes (the proxy's event hand-off:
            its main thread takes it in order with the packets).
    """

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        sc: Scenario,
        put: Callable[[tuple[str, str, bytes]], None],
    ) -> None:
        self.sight = RealtimeSight(sc)
        self._pub = None
        self.subscriber = None
        if self.sight.packets:
            self._pub = reliable_publisher(session, names.attacker_sight(run_id))
        if self.sight.truth:
            self.subscriber = session.declare_subscriber(
                names.states(run_id, "*"),
                lambda s: put(("state", str(s.key_expr), s.payload.to_bytes())),
            )

    def view(
        self, k: int, pending: Mapping[int, Packet] | None
    ) -> tuple[Mapping[int, Packet] | None, TrueStates | None]:
        """Step k's packets and true states for AttackModel.decide, its sight put on the record.

        Args:
            k: the step being decided.
            pending: sender -> its packet of step k taken so far.
        """
        packets, truth, sight = self.sight.view(k, pending)
        if sight is not None and self._pub is not None:
            self._pub.put(encode(sight))
        return packets, truth

    def states(self, payload: bytes) -> None:
        """A state batch taken in (one that does not decode is passed over: only agent
        processes put there, by the access rules)."""
        try:
            batch = decode(payload, StateBatch)
        except MessageError:
            return
        self.sight.states(batch.states)
