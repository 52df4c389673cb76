"""The formation in the plane: markers, labels, trails, the desired shape and the graph.

Nodes are named by network/names.node ("/agent/3", "/agent/3/label", "/trail/3", "/graph"),
the same parts as the agent's keys. The plane is the scene's xy plane. Sizes follow the
formation's extent, so a formation that spreads or diverges stays readable.
"""

from __future__ import annotations

import numpy as np
import viser

from testudo.dashboard.store import Snapshot
from testudo.network import names
from testudo.scenario import Scenario

LEADER = (230, 160, 20)
FOLLOWER = (40, 110, 220)
ATTACKED = (220, 40, 40)
DELIVERED = (40, 170, 70)
DROPPED = (220, 40, 40)
SHAPE = (150, 150, 150)
TRAIL_STEPS = 40


def desired_shape(leader: np.ndarray, scenario: Scenario) -> np.ndarray | None:
    """Followers' desired points: leader + f_i in the view's components (position view only)."""
    view = scenario.view
    if view is not None and view.kind == "speed_heading":
        return None  # speed and heading offsets are no positional offset
    i, j = view.components if view is not None else (0, 1)
    return np.array([leader + a.offset[[i, j]] for a in scenario.agents[1:]])


def arrow_points(p: np.ndarray, edges: list[tuple[int, int]], size: float) -> np.ndarray:
    """(E, 2, 3) sender -> receiver segments, shortened so heads stop at the marker."""
    pts = np.zeros((len(edges), 2, 3))
    for e, (s, r) in enumerate(edges):
        a, b = p[s], p[r]
        d = b - a
        norm = float(np.hypot(*d))
        cut = min(1.5 * size, 0.45 * norm)
        u = d / norm if norm > 0 else d
        pts[e, 0, :2], pts[e, 1, :2] = a + cut * u, b - cut * u
    return pts


class FormationScene:
    """Scene nodes of one scenario, updated from snapshots by the render thread."""

    def __init__(self, scene: viser.SceneApi, scenario: Scenario) -> None:
        self.scenario = scenario
        self.edges = [(e.sender, e.receiver) for e in scenario.edges]
        scene.set_up_direction("+z")
        self.grid = scene.add_grid("/grid", 20.0, 20.0, plane="xy", cell_size=1.0)
        self.markers, self.labels, self.trails = {}, {}, {}
        for a in scenario.agents:
            colour = LEADER if a.id == 0 else FOLLOWER
            self.markers[a.id] = scene.add_icosphere(
                names.node("agent", a.id), radius=1.0, color=colour, scale=0.1, visible=False
            )
            text = "leader 0" if a.id == 0 else f"agent {a.id}"
            self.labels[a.id] = scene.add_label(
                names.node("agent", a.id, "label"), text, position=(0.0, 0.0, 1.4)
            )
            self.trails[a.id] = scene.add_line_segments(
                names.node("trail", a.id),
                np.zeros((1, 2, 3)),
                colour,
                thickness=2.0,
                thickness_units="screen",
                visible=False,
            )
        self.shape = {}
        if desired_shape(np.zeros(2), scenario) is not None:
            for a in scenario.agents[1:]:
                self.shape[a.id] = scene.add_icosphere(
                    names.node("formation", a.id),
                    radius=1.0,
                    color=SHAPE,
                    opacity=0.3,
                    scale=0.1,
                    visible=False,
                )
        self.graph = scene.add_arrows(
            names.node("graph"),
            np.zeros((len(self.edges), 2, 3)),
            np.tile(DELIVERED, (len(self.edges), 1)),
            visible=False,
        )
        self.size = 0.1
        self.centre = np.zeros(2)
        self.extent = 1.0

    def draw(self, snap: Snapshot) -> None:
        """Show the newest complete planar positions and the newest proxy step's links."""
        complete = ~np.isnan(snap.planar).any(axis=(1, 2))
        if not complete.any():
            return
        last = np.flatnonzero(complete)[-1]
        p = snap.planar[last]
        shape = desired_shape(p[0], self.scenario)
        pts = p if shape is None else np.vstack([p, shape])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        self.centre, self.extent = (lo + hi) / 2, max(float(np.max(hi - lo)), 1.0)
        self.size = size = 0.03 * self.extent
        attacked = snap.attacked[last]
        for i, m in self.markers.items():
            m.position = (p[i, 0], p[i, 1], 0.0)
            m.scale = size
            if i > 0:
                m.color = ATTACKED if attacked[i] else FOLLOWER
            m.visible = True
        tail = snap.planar[max(0, last - TRAIL_STEPS) : last + 1]
        for i, trail in self.trails.items():
            seg = tail[:, i]
            seg = seg[~np.isnan(seg).any(axis=1)]
            if len(seg) >= 2:
                pts3 = np.zeros((len(seg) - 1, 2, 3))
                pts3[:, 0, :2], pts3[:, 1, :2] = seg[:-1], seg[1:]
                trail.points = pts3.astype(np.float32)
                trail.visible = True
        if shape is not None:
            for k, i in enumerate(self.shape):
                self.shape[i].position = (shape[k, 0], shape[k, 1], 0.0)
                self.shape[i].scale = 1.2 * size
                self.shape[i].visible = True
        dropped = set(snap.dropped_edges)
        self.graph.points = arrow_points(p, self.edges, size).astype(np.float32)
        self.graph.colors = np.array(
            [DROPPED if e in dropped else DELIVERED for e in self.edges], dtype=np.uint8
        )
        self.graph.shaft_radius, self.graph.head_radius = 0.15 * size, 0.45 * size
        self.graph.head_length = 1.2 * size
        self.graph.visible = True
