"""The dashboard's controls: attack commands to the proxy, clock commands to the clock.

The commands are testudo.model.messages' attack and clock commands, published on
names.attack_control / names.clock_control; the receiver applies them at a step boundary and
records them (with that step) on names.applied. The GUI handles live at server level, so every
browser shows and drives the same controls, and a late joiner sees their current values.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator

import viser

from testudo.model.messages import (
    AttackCommand,
    ClockCommand,
    Enable,
    Pace,
    Pause,
    Resume,
    SetAttack,
    SetMode,
    StepOnce,
    StopAll,
)
from testudo.model.scenario import Scenario

Publish = Callable[[AttackCommand | ClockCommand], None]

MAX_BURST_LIMIT = 20
PACE_LIMIT_HZ = 200.0


def dos_label(agent: int) -> str:
    """The label of agent `agent`'s DoS checkbox, "DoS on agent <agent>"."""
    return f"DoS on agent {agent}"


class Controls:
    """Checkboxes `DoS on agent <i>`, attack sliders and clock buttons, wired to publishers."""

    def __init__(
        self,
        gui: viser.GuiApi,
        scenario: Scenario,
        *,
        attack: Publish,
        clock: Publish,
        pace_hz: float = 10.0,
    ) -> None:
        self._attack, self._clock = attack, clock
        self._quiet = threading.local()  # set while the dashboard itself changes a value
        self._stopped = False  # after stop_all the proxy ignores attacks until "enable"
        followers = [a.id for a in scenario.agents if a.id > 0]
        with gui.add_folder("Attacks"):
            self.dos = {i: gui.add_checkbox(dos_label(i), initial_value=False) for i in followers}
            self.probability = gui.add_slider(
                "Attack probability",
                min=0.0,
                max=1.0,
                step=0.01,
                initial_value=scenario.attack.probability,
            )
            self.max_burst = gui.add_slider(
                "Max burst",
                min=0,
                max=max(MAX_BURST_LIMIT, scenario.attack.max_burst),
                step=1,
                initial_value=scenario.attack.max_burst,
            )
            self.stop_all_button = gui.add_button("Stop all attacks", color="red")
        with gui.add_folder("Clock"):
            self.pause_button = gui.add_button("Pause")
            self.resume_button = gui.add_button("Resume")
            self.step_button = gui.add_button("Step")
            self.pace = gui.add_slider(
                "Pace (Hz)", min=0.0, max=PACE_LIMIT_HZ, step=1.0, initial_value=pace_hz
            )
        for i, box in self.dos.items():
            box.on_update(lambda _e, i=i, box=box: self._on_dos(i, box.value))
        self.probability.on_update(
            lambda _e: self._send_attack(SetAttack(probability=float(self.probability.value)))
        )
        self.max_burst.on_update(
            lambda _e: self._send_attack(SetAttack(max_burst=int(self.max_burst.value)))
        )
        self.stop_all_button.on_click(lambda _e: self.stop_all())
        self.pause_button.on_click(lambda _e: self._send_clock(Pause()))
        self.resume_button.on_click(lambda _e: self._send_clock(Resume()))
        self.step_button.on_click(lambda _e: self._send_clock(StepOnce()))
        self.pace.on_update(lambda _e: self._send_clock(Pace(float(self.pace.value))))

    @contextlib.contextmanager
    def quietly(self) -> Iterator[None]:
        """Change handle values without publishing (to mirror what the run reports)."""
        self._quiet.on = True
        try:
            yield
        finally:
            self._quiet.on = False

    def _muted(self) -> bool:
        return getattr(self._quiet, "on", False)

    def _send_attack(self, cmd: AttackCommand) -> None:
        if self._muted():
            return
        arms = isinstance(cmd, SetAttack) or (isinstance(cmd, SetMode) and cmd.mode == "force")
        if self._stopped and arms:
            self._attack(Enable())  # re-arm the proxy after `Stop all attacks`
            self._stopped = False
        self._attack(cmd)

    def _send_clock(self, cmd: ClockCommand) -> None:
        if not self._muted():
            self._clock(cmd)

    def _on_dos(self, agent: int, checked: bool) -> None:
        self._send_attack(SetMode(agent, "force" if checked else "auto"))

    def stop_all(self) -> None:
        """`Stop all attacks`: the proxy disables every attack; the checkboxes clear."""
        self._attack(StopAll())
        self._stopped = True
        with self.quietly():
            for box in self.dos.values():
                box.value = False

    def show_pace(self, hz: float) -> None:
        """Mirror a pace the clock applied (from any source) without sending it back."""
        if abs(float(self.pace.value) - hz) > 1e-9:
            with self.quietly():
                self.pace.value = min(hz, PACE_LIMIT_HZ)
