"""The dashboard's real-time controls: freeze an agent's process for some milliseconds.

`Stall` publishes testudo.model.messages.Stall(agent, ms) on names.attack_control, as
`testudo attack --stall I --ms T` does, by the rules of [[attack.stall]]
(attack_config.stall_problem); the agent's process applies it and records it on
names.applied. The latency models ([[attack.latency]]) are switched and tuned beside the
other fault models (testudo.dashboard.model_controls). In a lockstep run no packet can be late
and no step overrun, so the controls are disabled there; they are enabled as soon as the run's
timing records show it is a real-time run after all (`testudo run --realtime` of a lockstep
file).
"""

from __future__ import annotations

import viser

from testudo.dashboard.controls import Publish
from testudo.model.attack_config import MAX_MS, stall_problem
from testudo.model.messages import Stall
from testudo.model.scenario import Scenario

STALL_MS = 500.0  # the default: 25 steps at a 20 ms period


class RealtimeControls:
    """A `Real time` folder: `Stall agent`, `Stall ms`, `Stall` and a line of feedback."""

    def __init__(self, gui: viser.GuiApi, scenario: Scenario, attack: Publish) -> None:
        self.scenario, self._attack = scenario, attack
        off = not scenario.run.realtime
        with gui.add_folder("Real time"):
            self.agent = gui.add_dropdown(
                "Stall agent",
                [str(a.id) for a in scenario.agents],
                initial_value=str(scenario.agents[-1].id),
                disabled=off,
            )
            self.ms = gui.add_number(
                "Stall ms", STALL_MS, min=1.0, max=MAX_MS, step=1.0, disabled=off
            )
            self.button = gui.add_button("Stall", disabled=off)
            self.note = gui.add_markdown(_OFF if off else "")
        self.button.on_click(lambda _e: self.stall())
        self.sent: list[Stall] = []

    @property
    def enabled(self) -> bool:
        """Whether the stall control can be used (a real-time run)."""
        return not self.button.disabled

    def enable(self) -> None:
        """The run turned out to be a real-time one (its timing records came)."""
        if not self.enabled:
            for h in (self.agent, self.ms, self.button):
                h.disabled = False
            self.note.content = ""

    def stall(self) -> Stall | None:
        """`Stall`: publish Stall(agent, ms), or say in the folder why not."""
        if not self.enabled:
            return None
        agent, ms = int(self.agent.value), float(self.ms.value)
        problem = stall_problem(len(self.scenario.agents), agent, ms)
        if problem is not None:
            self.note.content = f"stall not sent: {problem}"
            return None
        cmd = Stall(agent, ms)
        self._attack(cmd)
        self.sent.append(cmd)
        self.note.content = f"sent: freeze agent {agent} for {ms:g} ms"
        return cmd


_OFF = "a lockstep run: no packet is late and no step overruns, so there is nothing to stall"
