"""Live uPlot charts: each state component of x(k) (1) for every agent, the consensus
error of Definition 1, mean over followers of ||z_i(k) - z_0(k) - f_i||^2 on z (3), each
follower's formation error ||z_i - z_0 - f_i||^2 on a log scale, and beside it a strip of the
attacked steps per agent (agent i's line at height i, raised by 0.7 while i is attacked).

Every chart carries a filled "attacked" series on its own 0..1 scale, the share of followers
attacked at each step, so attack intervals show as shaded bands behind the curves. Charts show
the last `window` complete steps (all agents reported) against time t = k dt.
"""

from __future__ import annotations

import numpy as np
import viser

from testudo.agents.measures import consensus_error, formation_errors, offsets_of
from testudo.dashboard.store import Snapshot
from testudo.model.scenario import Scenario

PALETTE = ("#e6a014", "#2a6edc", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf")
ATTACK_SERIES = {
    "label": "attacked share",
    "stroke": "rgba(220,40,40,0.35)",
    "fill": "rgba(220,40,40,0.15)",
    "scale": "att",
    "width": 0,
}
SCALES = {"x": {"time": False}, "att": {"range": (0.0, 1.0)}}
LOG_SCALES = {"x": {"time": False}, "y": {"distr": 3}}  # uPlot: distr 3 is log10
STRIP_RISE = 0.7


def component_names(scenario: Scenario) -> list[str]:
    """Chart titles: [view] state_names, else x[c] (with speed / heading from the view)."""
    names = list(scenario.state_labels)
    view = scenario.view
    if scenario.state_names is None and view is not None and view.kind == "speed_heading":
        v, th = view.components
        names[v], names[th] = f"x[{v}] speed", f"x[{th}] heading"
    return names


def _agent_series(scenario: Scenario) -> list[dict]:
    out = [{"label": "t"}]
    for a in scenario.agents:
        label = "leader 0" if a.id == 0 else f"agent {a.id}"
        out.append({"label": label, "stroke": PALETTE[a.id % len(PALETTE)], "width": 1.5})
    return out


class LivePlots:
    """One chart per state component plus the consensus error chart."""

    def __init__(self, gui: viser.GuiApi, scenario: Scenario, *, window: int = 400) -> None:
        self.scenario = scenario
        self.window = window
        self.offsets = offsets_of(scenario)
        n_agents = len(scenario.agents)
        empty = np.zeros(1)
        with gui.add_folder("Plots"):
            self.components = [
                gui.add_uplot(
                    (empty,) * (n_agents + 2),
                    (*_agent_series(scenario), ATTACK_SERIES),
                    title=title,
                    scales=SCALES,
                    aspect=1.6,
                )
                for title in component_names(scenario)
            ]
            self.error = gui.add_uplot(
                (empty, empty, empty),
                (
                    {"label": "t"},
                    {"label": "consensus error", "stroke": "#222", "width": 1.5},
                    ATTACK_SERIES,
                ),
                title="consensus error (Definition 1)",
                scales=SCALES,
                aspect=1.6,
            )
            followers = [a.id for a in scenario.agents[1:]]
            self.formation = gui.add_uplot(
                (empty,) * (len(followers) + 1),
                (
                    {"label": "t"},
                    *(
                        {"label": f"agent {i}", "stroke": PALETTE[i % len(PALETTE)], "width": 1.2}
                        for i in followers
                    ),
                ),
                title="formation error ||z_i - z_0 - f_i||^2 (log)",
                scales=LOG_SCALES,
                aspect=1.6,
            )
            self.strip = gui.add_uplot(
                (empty,) * (len(followers) + 1),
                (
                    {"label": "t"},
                    *(
                        {"label": f"agent {i}", "stroke": PALETTE[i % len(PALETTE)], "width": 1.5}
                        for i in followers
                    ),
                ),
                title="attacked steps (raised: attacked)",
                scales={"x": {"time": False}, "y": {"range": (0.5, len(followers) + 1.0)}},
                aspect=2.4,
            )

    def data(
        self, snap: Snapshot, upto: int | None = None
    ) -> tuple[np.ndarray, list[np.ndarray], np.ndarray, np.ndarray]:
        """(t, [x component c as [step, agent]], consensus error, attacked share) of the window."""
        complete = ~np.isnan(snap.x).any(axis=(1, 2))
        if upto is not None:
            complete[upto + 1 :] = False
        idx = np.flatnonzero(complete)[-self.window :]
        t = snap.steps[idx] * self.scenario.run.dt
        comps = [snap.x[idx, :, c] for c in range(snap.x.shape[2])]
        err = consensus_error(snap.z[idx], self.offsets)
        share = snap.attacked[idx, 1:].mean(axis=1) if snap.attacked.shape[1] > 1 else 0 * t
        return t, comps, err, share

    def per_follower(self, snap: Snapshot, upto: int | None = None):
        """(t, e [step, follower], strip [step, follower]) over the window, at most to `upto`."""
        complete = ~np.isnan(snap.z).any(axis=(1, 2))
        if upto is not None:
            complete[upto + 1 :] = False
        idx = np.flatnonzero(complete)[-self.window :]
        e = formation_errors(snap.z[idx], self.offsets)
        ids = np.arange(1, snap.z.shape[1])
        strip = ids + STRIP_RISE * snap.attacked[idx, 1:]
        return snap.steps[idx] * self.scenario.run.dt, e, strip

    def draw(self, snap: Snapshot, upto: int | None = None) -> None:
        """Every chart from `snap`, up to its step index `upto` (a replay) or to the end."""
        t, comps, err, share = self.data(snap, upto)
        if len(t) < 2:
            return
        for handle, xc in zip(self.components, comps, strict=True):
            handle.data = (t, *(xc[:, a] for a in range(xc.shape[1])), share)
        self.error.data = (t, err, share)
        tf, e, strip = self.per_follower(snap, upto)
        # log scale: a zero or overflowed error has no place on it
        e = np.where(np.isfinite(e) & (e > 0), e, np.nan)
        self.formation.data = (tf, *(e[:, f] for f in range(e.shape[1])))
        self.strip.data = (tf, *(strip[:, f] for f in range(strip.shape[1])))
