"""The dashboard's host controls (`testudo run --hosts`, docs/hosts.md): cut a host off.

`Partition` publishes testudo.model.messages.Cut(host, ms) on names.hosts_control, as
`testudo attack --partition HOST --ms T` does; the launcher, which owns the hosts' links,
sets the host's link down for that long and puts the cut's start and end on the record.
Only a scenario with [[hosts]] gets the folder; the first host (the hub's) cannot be cut.
"""

from __future__ import annotations

from collections.abc import Callable

import viser

from testudo.model.messages import Cut
from testudo.model.scenario import Scenario

PARTITION_MS = 500.0  # the default: 25 steps at a 20 ms period
MAX_PARTITION_MS = 60_000.0


class HostControls:
    """A `Hosts` folder: `Partition host`, `Partition ms`, `Partition` and a line of feedback."""

    def __init__(
        self, gui: viser.GuiApi, scenario: Scenario, publish: Callable[[Cut], None]
    ) -> None:
        self._publish = publish
        names = [h.name for h in scenario.hosts[1:]]
        with gui.add_folder("Hosts"):
            self.host = gui.add_dropdown("Partition host", names, initial_value=names[-1])
            self.ms = gui.add_number("Partition ms", PARTITION_MS, min=1.0,
                                     max=MAX_PARTITION_MS, step=1.0)  # fmt: skip
            self.button = gui.add_button("Partition")
            self.note = gui.add_markdown("")
        self.button.on_click(lambda _e: self.partition())
        self.sent: list[Cut] = []

    def partition(self) -> Cut:
        """`Partition`: publish Cut(host, ms)."""
        cmd = Cut(str(self.host.value), float(self.ms.value))
        self._publish(cmd)
        self.sent.append(cmd)
        self.note.content = f"sent: {cmd.host}'s link down for {cmd.ms:g} ms"
        return cmd


def host_controls(
    gui: viser.GuiApi, scenario: Scenario, publish: Callable[[Cut], None]
) -> HostControls | None:
    """The Hosts folder of a scenario with two hosts or more, else None."""
    return HostControls(gui, scenario, publish) if len(scenario.hosts) > 1 else None
