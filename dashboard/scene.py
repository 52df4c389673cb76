"""The formation in the plane: markers, labels, trails, the desired shape and the graph.

Nodes are named by testudo.logformat.names.node ("/agent/3", "/agent/3/label", "/trail/3",
"/graph"), the same parts as the agent's keys; an overlaid run of a replay puts its nodes under
its own prefix ("/run/1/agent/3"). The plane is the scene's xy plane.

Two frames (the `Frame` control):
- World: the points of the scenario's [view] (testudo.dashboard.store);
- Leader: every agent relative to agent 0. For a position view that is p_i - p_0; for a
  speed / heading view it is (x_i - x_0) in those two components, since a position integrated
  from an unbounded speed means nothing. The paper's A has rho(A) = 1.118: x(k) grows like
  1.118^k (1e18 by step 390), while the formation x_i - x_0 stays bounded, so Leader is the
  default whenever rho(A) > 1.

The scene holds float32 in the browser (WebGL): beyond 3.4e38 nothing renders, and far-apart
big numbers lose all precision. So points are drawn as (p - origin) / unit: the identity while
the formation is small and near the origin, else centred on the formation with unit a power of
ten (the status says "1 grid cell = 1e+09"); the camera follows what is drawn.
"""

from __future__ import annotations

import math

import numpy as np
import viser

from testudo.dashboard.store import Snapshot
from testudo.logformat import names
from testudo.model.scenario import Scenario

LEADER = (230, 160, 20)
FOLLOWER = (40, 110, 220)
ATTACKED = (220, 40, 40)
DELIVERED = (40, 170, 70)
DROPPED = (220, 40, 40)
SHAPE = (150, 150, 150)
TRAIL_STEPS = 40
FRAMES = ("World", "Leader")
SMALL = 100.0  # a formation this wide, this near the origin, is drawn as it is


def leader_grows(scenario: Scenario) -> float | None:
    """rho(A) when the leader's free motion x_0(k+1) = A x_0(k) grows without bound, else None."""
    rho = float(np.max(np.abs(np.linalg.eigvals(scenario.dynamics.A))))
    return rho if rho > 1.0 + 1e-9 else None


def default_frame(scenario: Scenario) -> str:
    """Leader when the absolute states grow without bound (rho(A) > 1), else World."""
    return "Leader" if leader_grows(scenario) is not None else "World"


def _components(scenario: Scenario) -> tuple[int, int]:
    view = scenario.view
    return view.components if view is not None else (0, min(1, scenario.dynamics.n - 1))


def frame_points(scenario: Scenario, x: np.ndarray, planar: np.ndarray, frame: str) -> np.ndarray:
    """Points [step, agent, 2] to draw in `frame` from true states x and World points."""
    if frame == "World":
        return planar
    view = scenario.view
    if view is not None and view.kind == "speed_heading":
        i, j = view.components
        return (x - x[:, :1])[:, :, [i, j]]
    return planar - planar[:, :1]


def desired_shape(leader: np.ndarray, scenario: Scenario, frame: str = "World"):
    """Followers' desired points, leader + f_i in the view's components, or None.

    In the World frame of a speed / heading view there is none (speed and heading offsets are
    no positional offset); in the Leader frame it is f_i itself.
    """
    view = scenario.view
    if frame == "World" and view is not None and view.kind == "speed_heading":
        return None
    i, j = _components(scenario)
    base = np.zeros(2) if frame == "Leader" else leader
    return np.array([base + a.offset[[i, j]] for a in scenario.agents[1:]])


def scene_transform(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, float]:
    """(origin, unit) that bring the box [lo, hi] to a few grid cells (see the module doc)."""
    extent = float(np.max(hi - lo))
    centre = (lo + hi) / 2
    if extent <= SMALL and float(np.max(np.abs(centre))) <= SMALL:
        return np.zeros(2), 1.0
    unit = 10.0 ** math.ceil(math.log10(max(extent, 1e-300) / 10.0)) if extent > 0 else 1.0
    return np.round(centre / unit) * unit, max(unit, 1.0)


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


def camera_sees(
    points: np.ndarray,
    *,
    position: np.ndarray,
    look_at: np.ndarray,
    fov: float,
    aspect: float,
    near: float,
    far: float,
    up: tuple[float, float, float] = (0.0, 0.0, 1.0),
) -> np.ndarray:
    """Which 3D points a perspective camera (vertical `fov` in radians) shows, as three.js."""
    pos, target = np.asarray(position, float), np.asarray(look_at, float)
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.asarray(up, float))
    right /= np.linalg.norm(right)
    true_up = np.cross(right, fwd)
    rel = np.asarray(points, float) - pos
    depth = rel @ fwd
    half_h = np.tan(fov / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        sx, sy = (rel @ right) / depth, (rel @ true_up) / depth
    inside = (np.abs(sx) <= half_h * aspect) & (np.abs(sy) <= half_h)
    return np.isfinite(depth) & (depth > near) & (depth < far) & inside


class FormationScene:
    """Scene nodes of one run of a scenario, updated from snapshots by the render thread."""

    def __init__(
        self,
        scene: viser.SceneApi,
        scenario: Scenario,
        *,
        prefix: tuple[object, ...] = (),
        colour: tuple[int, int, int] | None = None,
        label: str = "",
        grid: bool = True,
    ) -> None:
        self.scenario = scenario
        self.edges = [(e.sender, e.receiver) for e in scenario.edges]
        self.colour = colour
        scene.set_up_direction("+z")
        if grid:
            self.grid = scene.add_grid("/grid", 20.0, 20.0, plane="xy", cell_size=1.0)
        self.markers, self.labels, self.trails = {}, {}, {}
        for a in scenario.agents:
            base = LEADER if a.id == 0 else FOLLOWER
            c = base if colour is None else colour
            self.markers[a.id] = scene.add_icosphere(
                names.node(*prefix, "agent", a.id), radius=1.0, color=c, scale=0.1, visible=False
            )
            text = ("leader 0" if a.id == 0 else f"agent {a.id}") + label
            self.labels[a.id] = scene.add_label(
                names.node(*prefix, "agent", a.id, "label"), text, position=(0.0, 0.0, 1.4)
            )
            self.trails[a.id] = scene.add_line_segments(
                names.node(*prefix, "trail", a.id),
                np.zeros((1, 2, 3)),
                c,
                thickness=2.0,
                thickness_units="screen",
                visible=False,
            )
        self.shape = {
            a.id: scene.add_icosphere(
                names.node(*prefix, "formation", a.id),
                radius=1.0,
                color=SHAPE,
                opacity=0.3,
                scale=0.1,
                visible=False,
            )
            for a in scenario.agents[1:]
        }
        self.graph = scene.add_arrows(
            names.node(*prefix, "graph"),
            np.zeros((len(self.edges), 2, 3)),
            np.tile(DELIVERED, (len(self.edges), 1)),
            visible=False,
        )
        self.size = 0.1
        self.centre = np.zeros(2)  # of what is drawn, in scene units
        self.extent = 1.0
        self.origin, self.unit = np.zeros(2), 1.0
        self.points: np.ndarray | None = None  # the agents' points last drawn, record units
        self.shown_step = -1

    def bounds(self, snap: Snapshot, frame: str, upto: int | None = None):
        """(step index, agents' points, shape points or None, lo, hi) of the newest complete
        step (at or before index `upto`), or None when there is none."""
        p_all = frame_points(self.scenario, snap.x, snap.planar, frame)
        complete = ~np.isnan(p_all).any(axis=(1, 2))
        if upto is not None:
            complete[upto + 1 :] = False
        if not complete.any():
            return None
        last = int(np.flatnonzero(complete)[-1])
        p = p_all[last]
        shape = desired_shape(p[0], self.scenario, frame)
        pts = p if shape is None else np.vstack([p, shape])
        finite = pts[np.isfinite(pts).all(axis=1)]
        if not len(finite):
            return None
        return last, p_all, shape, finite.min(axis=0), finite.max(axis=0)

    def to_scene(self, p: np.ndarray) -> np.ndarray:
        """Record units -> scene units (the transform of the last frame drawn)."""
        return (np.asarray(p, float) - self.origin) / self.unit

    def draw(
        self,
        snap: Snapshot,
        frame: str = "World",
        *,
        upto: int | None = None,
        transform: tuple[np.ndarray, float] | None = None,
    ) -> bool:
        """Show the newest complete step (at or before index `upto`) and its proxy's links.

        `transform`: (origin, unit) shared by overlaid runs; default: fitted to this run.
        """
        found = self.bounds(snap, frame, upto)
        if found is None:
            return False
        last, p_all, shape, lo, hi = found
        self.origin, self.unit = transform if transform is not None else scene_transform(lo, hi)
        p = self.to_scene(p_all[last])
        slo, shi = self.to_scene(lo), self.to_scene(hi)
        self.centre, self.extent = (slo + shi) / 2, max(float(np.max(shi - slo)), 1.0)
        self.size = size = 0.03 * self.extent
        self.points, self.shown_step = p_all[last], int(snap.steps[last])
        attacked = snap.attacked[last]
        for i, m in self.markers.items():
            m.position = (p[i, 0], p[i, 1], 0.0)
            m.scale = size
            if i > 0 and self.colour is None:
                m.color = ATTACKED if attacked[i] else FOLLOWER
            m.visible = True
        tail = self.to_scene(p_all[max(0, last - TRAIL_STEPS) : last + 1])
        for i, trail in self.trails.items():
            seg = tail[:, i]
            seg = seg[np.isfinite(seg).all(axis=1)]
            if len(seg) >= 2:
                pts3 = np.zeros((len(seg) - 1, 2, 3))
                pts3[:, 0, :2], pts3[:, 1, :2] = seg[:-1], seg[1:]
                trail.points = pts3.astype(np.float32)
                trail.visible = True
            else:
                trail.visible = False
        for k, i in enumerate(self.shape):
            if shape is None:
                self.shape[i].visible = False
                continue
            q = self.to_scene(shape[k])
            self.shape[i].position = (q[0], q[1], 0.0)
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
        return True


def camera_pose(centre: np.ndarray, extent: float) -> tuple[tuple, tuple, float, float]:
    """(position, look_at, near, far) of the camera that frames a formation from above."""
    cx, cy = float(centre[0]), float(centre[1])
    h = 1.6 * extent + 2.0
    return (cx, cy - 0.3 * h, h), (cx, cy, 0.0), 0.001 * h, 100.0 * h


def follow(server: viser.ViserServer, centre: np.ndarray, extent: float) -> None:
    """Point every client's camera (and a late joiner's) at the formation."""
    position, look_at, near, far = camera_pose(centre, extent)
    cams = [server.initial_camera, *(c.camera for c in server.get_clients().values())]
    for cam in cams:
        cam.near, cam.far = near, far
        # position first: a client camera's position setter drags look_at along with it
        cam.position = position
        cam.look_at = look_at
