"""Deception attacks on packets in flight: false-data injection and replay.

DoS takes packets away; these change them. Both act in the one delivery rule
(testudo.agents.delivery), on the packets of a step before the DoS and delay decide their
fate, so the simulator and the proxy change the same packets the same way.

- :class:`testudo.model.attack_config.Inject` on edge j -> i at step k, with probability p per
packet
  (beta_k ~ Bernoulli(p)): the delivered x^_j is x^_j + a with a = value (offset),
  value (k - start) (ramp), x^_j * value elementwise (scale), or N(0, diag value) (noise).
  u_prev is left alone.
- :class:`testudo.model.attack_config.Replay`: the packets j sent in steps [c0, c1) are recorded;
  from `start` on, edge j -> i gets captured packet number (k - start) mod (their count)
  instead of the live one, stamped with the current step k.

Per step and inject model each edge draws one uniform and n normals from its own stream
(testudo.agents.noise.Stream.INJECT) whatever happens, so live switches never shift a stream.
Replays come first, then the injections, in file order. Every changed packet gives a
:class:`testudo.model.messages.Deceived` record with the packet as sent and as delivered.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from testudo.agents.noise import Stream, model_rng
from testudo.model.attack_config import Deception, Inject, Replay, retune_deception
from testudo.model.errors import CommandError
from testudo.model.messages import Deceived, Packet, SwitchModel, TuneModel, vector
from testudo.model.scenario import Scenario


@dataclasses.dataclass(frozen=True, eq=False)
class DeceptionStep:
    """The deception of one step: which edges each attack changes and the noise drawn.

    Attributes:
        step: k.
        models: the attacks as configured at k (live changes included).
        hit: per model, edge -> its packet is changed at k (active, switched on, drawn).
        noise: per inject model, edge -> the n standard normals of k.
    """

    step: int
    models: tuple[Deception, ...]
    hit: tuple[dict[tuple[int, int], bool], ...]
    noise: tuple[dict[tuple[int, int], np.ndarray], ...]
    deceiver: Deceiver

    def apply(
        self, receiver: int, packets: Mapping[int, Packet]
    ) -> tuple[Mapping[int, Packet], tuple[Deceived, ...]]:
        """`packets` (sender -> packet of this step) as `receiver` is to get them, and the
        ground truth of every one changed."""
        return self.deceiver.apply(self, receiver, packets)


class Deceiver:
    """The injections and replays of one run (reference streams, testudo.agents.noise)."""

    def __init__(self, scenario: Scenario, *, run: int = 0) -> None:
        self.models: list[Deception] = list(scenario.attack.deceptions)
        self.n = scenario.dynamics.n
        seed = scenario.run.seed
        inject = [m for m in self.models if isinstance(m, Inject)]
        self._rngs: list[dict[tuple[int, int], np.random.Generator]] = []
        for m in self.models:
            if isinstance(m, Inject):
                i = inject.index(m)
                self._rngs.append({e: model_rng(Stream.INJECT, seed, run, i, e) for e in m.edges})
            else:
                self._rngs.append({})
        self.on: list[dict[tuple[int, int], bool]] = [dict.fromkeys(m.edges, True)
                                                      for m in self.models]  # fmt: skip
        # per replay: captured step -> packet (the sender's, as it sent it)
        self._captured: list[dict[int, dict[int, Packet]]] = [{} for _ in self.models]
        self._into = {
            r: [(i, e[0]) for i, m in enumerate(self.models) for e in m.edges if e[1] == r]
            for r in {e[1] for m in self.models for e in m.edges}
        }

    @property
    def names(self) -> tuple[str, ...]:
        """The deception models' names, "inject[0]", "replay[0]", ..., in scenario order."""
        return tuple(m.name for m in self.models)

    def draw(self, k: int, *, exempt: frozenset[int] = frozenset()) -> DeceptionStep:
        """The deception of step k (steps in order: the streams advance). `exempt`: receivers
        no attack may touch now (a live "off" or "stop all")."""
        hit, noise = [], []
        for i, m in enumerate(self.models):
            h: dict[tuple[int, int], bool] = {}
            z: dict[tuple[int, int], np.ndarray] = {}
            live = m.active(k)
            for e in m.edges:
                on = live and self.on[i][e] and e[1] not in exempt
                if isinstance(m, Inject):
                    g = self._rngs[i][e]
                    u = g.random()
                    z[e] = g.standard_normal(self.n)
                    on = on and u < m.probability
                h[e] = on
            hit.append(h)
            noise.append(z)
        return DeceptionStep(k, tuple(self.models), tuple(hit), tuple(noise), self)

    def apply(
        self, d: DeceptionStep, receiver: int, packets: Mapping[int, Packet]
    ) -> tuple[Mapping[int, Packet], tuple[Deceived, ...]]:
        """The packets a receiver gets after the deceptions of this step, and what changed.

        Args:
            d: the step's deception draws and live switches.
            receiver: the receiving agent.
            packets: {sender: packet} as delivered.

        Returns:
            ({sender: packet} as the receiver gets them, the ground truth of every changed packet).
        """
        k = d.step
        todo = self._into.get(receiver, [])
        if not todo:
            return packets, ()
        out = dict(packets)
        by: dict[int, list[str]] = {}
        source: dict[int, int] = {}
        for i, s in todo:  # replays first (file order keeps injections after them)
            m = d.models[i]
            if not isinstance(m, Replay) or s not in packets:
                continue
            cap = self._captured[i]
            if m.capture_start <= k < m.capture_stop:
                cap.setdefault(s, {})[k] = packets[s]
            seq = cap.get(s)
            if d.hit[i][(s, receiver)] and seq:
                steps = sorted(seq)
                src = seq[steps[(k - m.start) % len(steps)]]
                out[s] = Packet(k, s, src.x_hat, src.u_prev)
                by.setdefault(s, []).append(m.name)
                source[s] = src.step
        for i, s in todo:
            m = d.models[i]
            if not isinstance(m, Inject) or s not in packets or not d.hit[i][(s, receiver)]:
                continue
            p = out[s]
            x, v = vector(p.x_hat), np.array(m.value)
            if m.mode == "offset":
                x = x + v
            elif m.mode == "ramp":
                x = x + v * (k - m.start)
            elif m.mode == "scale":
                x = x * v
            else:
                x = x + np.sqrt(v) * d.noise[i][(s, receiver)]
            out[s] = Packet(p.step, s, x.tolist(), p.u_prev)
            by.setdefault(s, []).append(m.name)
        truth = tuple(
            Deceived(s, packets[s].step, names, packets[s], out[s], source.get(s))
            for s, names in sorted(by.items())
        )
        return out, truth

    def command(self, command: SwitchModel | TuneModel) -> SwitchModel | TuneModel:
        """A live switch or retune of one attack (raises CommandError with the reason)."""
        i = self.names.index(command.model)
        m = self.models[i]
        if isinstance(command, SwitchModel):
            edges = [e for e in m.edges if command.target is None or e[1] == command.target]
            if not edges:
                raise CommandError(f"target: attack {m.name} does not reach agent {command.target}")
            for e in edges:
                self.on[i][e] = command.on
            return command
        try:
            self.models[i] = retune_deception(m, dict(command.values))
        except ValueError as exc:
            raise CommandError(str(exc)) from None
        return command
