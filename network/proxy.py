"""The attack proxy: the only path between agents, and the only place a packet is lost.

It subscribes to every agent's packet key. When all N+1 packets of step k are in, it applies
the live commands that arrived meanwhile (names.attack_control, recorded on
names.applied(run, "proxy") with the step), asks :class:`network.dos.AttackModel` for the
paper's alpha_i(k) (and the windows, periodic attacks, link scope), and publishes one inbox per
follower with the ORIGINAL packet objects it received (floats round-trip exactly through
JSON), then one proxy/step record with sent = dropped + delivered. Steps are processed in
order, so a run is deterministic whatever the machine load. At the end it publishes a summary:
per receiver the nominal and effective attack rate (the burst bound lowers alpha), the
measured rate and the longest burst.
"""

from __future__ import annotations

import queue
from typing import Any

import zenoh

from agents.theory import effective_attack_rate
from network import codec, names
from network.dos import AttackModel, CommandError
from network.role import Lifetime, declare_alive
from network.session import reliable_publisher
from testudo.scenario import Scenario


class AttackStats:
    """Per receiver: attacked steps and the longest run of consecutive attacked steps."""

    def __init__(self, receivers: tuple[int, ...]) -> None:
        self.steps = 0
        self.attacked = dict.fromkeys(receivers, 0)
        self.longest = dict.fromkeys(receivers, 0)
        self._run = dict.fromkeys(receivers, 0)

    def add(self, attacked: tuple[int, ...]) -> None:
        self.steps += 1
        hit = set(attacked)
        for r in self.attacked:
            self._run[r] = self._run[r] + 1 if r in hit else 0
            self.attacked[r] += r in hit
            self.longest[r] = max(self.longest[r], self._run[r])

    def summary(self, sc: Scenario) -> dict[str, Any]:
        cfg = sc.attack
        alpha, d = cfg.probability, cfg.max_burst
        receivers = {}
        for r in self.attacked:
            targeted = r in cfg.targets
            receivers[str(r)] = {
                "nominal": alpha if targeted else 0.0,
                "effective": effective_attack_rate(alpha, d) if targeted else 0.0,
                "measured": self.attacked[r] / self.steps if self.steps else 0.0,
                "longest_burst": self.longest[r],
            }
        return {"steps": self.steps, "max_burst": d, "receivers": receivers}


class Proxy:
    """The proxy of one run on an open session; `run()` returns after the last step."""

    def __init__(self, session: zenoh.Session, run_id: str, sc: Scenario, life: Lifetime) -> None:
        self.sc, self.run_id, self.life = sc, run_id, life
        self.model = AttackModel(sc)
        self.stats = AttackStats(self.model.followers)
        self._senders = {r: [j for j, _ in sc.in_neighbours(r)] for r in self.model.followers}
        self._events: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._pending: dict[int, dict[int, dict[str, Any]]] = {}
        self._commands: list[bytes] = []
        self._pub_inbox = {
            r: reliable_publisher(session, names.inbox(run_id, r)) for r in self._senders
        }
        self._pub_step = reliable_publisher(session, names.proxy_step(run_id))
        self._pub_applied = reliable_publisher(session, names.applied(run_id, "proxy"))
        self._pub_summary = reliable_publisher(session, names.proxy_summary(run_id))
        self._subs = [
            session.declare_subscriber(names.name(run_id, "agent", "*", "packet"), self._on_packet),
            session.declare_subscriber(names.attack_control(run_id), self._on_command),
        ]
        self._token = declare_alive(session, run_id, "proxy")

    def _on_packet(self, sample: zenoh.Sample) -> None:
        self._events.put(("packet", sample.payload.to_bytes()))

    def _on_command(self, sample: zenoh.Sample) -> None:
        self._events.put(("command", sample.payload.to_bytes()))

    def _take(self, payload: bytes) -> None:
        sc = self.sc
        try:
            obj = codec.decode(payload)
            p = codec.packet_from(obj, sc.dynamics.n, sc.dynamics.m)
        except codec.CodecError:
            return  # not ours to deliver; agents only ever send valid packets
        if 0 <= p.sender < len(sc.agents):
            self._pending.setdefault(p.step, {})[p.sender] = obj

    def _apply_commands(self, k: int) -> None:
        for raw in self._commands:
            msg: dict[str, Any] = {"step": k}
            try:
                cmd = codec.decode(raw)
                msg["command"] = self.model.apply(cmd)
            except (codec.CodecError, CommandError) as exc:
                msg["command"] = raw.decode(errors="replace")
                msg["error"] = str(exc)
            self._pub_applied.put(codec.encode(msg))
        self._commands.clear()

    def _deliver(self, k: int, packets: dict[int, dict[str, Any]]) -> None:
        self._apply_commands(k)
        decision = self.model.decide(k)
        lost = set(decision.dropped_edges)
        delivered = 0
        for r, senders in self._senders.items():
            got = [j for j in senders if (j, r) not in lost]
            delivered += len(got)
            inbox = {
                "step": k,
                "receiver": r,
                "packets": [packets[j] for j in got],
                "dropped": [j for j in senders if (j, r) in lost],
            }
            self._pub_inbox[r].put(codec.encode(inbox))
        sent = len(self.sc.edges)
        assert sent == delivered + len(decision.dropped_edges), "sent != dropped + delivered"
        step = codec.step_msg(decision, sent, delivered, link=self.model.scope == "link")
        self._pub_step.put(codec.encode(step))
        self.stats.add(decision.attacked)

    def run(self) -> bool:
        """Process every step; True when all were done, False when stopped early."""
        everyone = len(self.sc.agents)
        k = 0
        while k < self.sc.run.steps:
            try:
                kind, payload = self._events.get(timeout=0.2)
            except queue.Empty:
                if self.life.done():
                    return False
                continue
            if kind == "command":
                self._commands.append(payload)
            else:
                self._take(payload)
            while len(self._pending.get(k, ())) == everyone:
                self._deliver(k, self._pending.pop(k))
                k += 1
        self._pub_summary.put(codec.encode(self.stats.summary(self.sc)))
        return True

    def close(self) -> None:
        self._token.undeclare()
        for s in self._subs:
            s.undeclare()
