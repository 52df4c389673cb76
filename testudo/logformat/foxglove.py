"""Foxglove-native channels: the recorder derives the formation for Foxglove / Lichtblick.

Alongside the run's own channels, the recorder (and `simulate --record`) writes

- names.SCENE_TOPIC, a foxglove.SceneUpdate (JSON, Foxglove's own JSON schema, shipped in
  testudo/logformat/schemas/ from the npm package @foxglove/schemas 2.1.0): one sphere and label per
  agent, the desired shape f_i and the graph's links (green delivered, red dropped), in the
  leader's frame ("leader": every agent at (x_i - x_0) in the [view]'s two components), which
  stays bounded where the absolute states grow like rho(A)^k. Foxglove's 3D panel shows it
  with no custom code;
- names.FORMATION_TOPIC, a testudo.model.messages.Formation: each follower's formation error
  e_i(k) = ||z_i - z_0 - f_i||^2, their mean (Definition 1) and alpha_i(k), for plots.

Both for at most SCENE_HZ steps per second of log time (the panel draws no faster), and at
most AGENT_STEPS_HZ agent-steps per second (up to 33 agents 60 scenes a second, 100 agents
20, 1,000 agents 2; each one built for every step was 30 % of the recorder's time at
N = 1000, and at 6,000 agent-steps a second still a fifth of it at N = 100, py-spy), and
always the last step. A step is chosen at its first message, from the {"step":K, prefix alone: the
other steps cost the recorder no decoding (a 100,000-step soak's recorder fell behind its
FIFO and grew when every step was derived). A chosen step needs every agent's state and the
proxy's record of it; chosen steps that never complete (a dead agent) are forgotten after
PENDING of them.
"""

from __future__ import annotations

import importlib.resources
import json
import math

import msgspec
import numpy as np

from testudo.logformat import names
from testudo.model.formation import consensus_error, formation_errors
from testudo.model.messages import Formation, ProxyStep, State, encode, json_schema, vector
from testudo.model.scenario import Scenario

SCENE_HZ = 60.0
AGENT_STEPS_HZ = 2000.0
PENDING = 256
SCENE_SCHEMA = "foxglove.SceneUpdate"
FRAME_ID = "leader"
LEADER = (0.90, 0.63, 0.08, 1.0)
FOLLOWER = (0.16, 0.43, 0.86, 1.0)
ATTACKED = (0.86, 0.16, 0.16, 1.0)
DELIVERED = (0.16, 0.67, 0.27, 1.0)
DROPPED = (0.86, 0.16, 0.16, 1.0)
SHAPE = (0.6, 0.6, 0.6, 0.35)
_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def scene_schema() -> dict:
    """Foxglove's published JSON schema of foxglove.SceneUpdate (testudo/logformat/schemas/)."""
    res = importlib.resources.files("testudo.logformat") / "schemas" / f"{SCENE_SCHEMA}.json"
    return json.loads(res.read_text(encoding="utf-8"))


def derived_schema(topic: str) -> tuple[str, dict] | None:
    """(schema name, JSON schema) of a derived topic, None for any other topic."""
    if topic == names.SCENE_TOPIC:
        return SCENE_SCHEMA, scene_schema()
    if topic == names.FORMATION_TOPIC:
        schema = json_schema(Formation)
        return schema.get("title", "testudo.Formation"), schema
    return None


def _step_of(payload: bytes) -> int | None:
    """K of a message that starts {"step":K, (testudo.model.messages puts the step first)."""
    if not payload.startswith(b'{"step":'):
        return None
    end = payload.find(b",", 8)
    try:
        return int(payload[8:end])
    except ValueError:
        return None


def _time(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _colour(c: tuple[float, float, float, float]) -> dict:
    return {"r": c[0], "g": c[1], "b": c[2], "a": c[3]}


def _pose(x: float, y: float) -> dict:
    return {"position": {"x": x, "y": y, "z": 0.0}, "orientation": _IDENTITY}


def _entity(ns: int, eid: str, step: int, **prims: list) -> dict:
    out = {
        "timestamp": _time(ns),
        "frame_id": FRAME_ID,
        "id": eid,
        "lifetime": {"sec": 0, "nsec": 0},  # until replaced
        "frame_locked": False,
        "metadata": [{"key": "step", "value": str(step)}],
    }
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts"):
        out[kind] = prims.get(kind, [])
    out["models"] = []
    return out


class DerivedChannels:
    """Turns a run's messages (key, payload, log time) into the derived channels' messages."""

    def __init__(self, scenario: Scenario, run_id: str) -> None:
        self.scenario, self.run_id = scenario, run_id
        view = scenario.view
        self.comps = list(
            view.components if view is not None else (0, min(1, scenario.dynamics.n - 1))
        )
        self.offsets = np.array([a.offset for a in scenario.agents])
        self.n_agents = len(scenario.agents)
        self.edges = [(e.sender, e.receiver) for e in scenario.edges]
        self.in_edges = {
            a.id: [s for s, _ in scenario.in_neighbours(a.id)] for a in scenario.agents
        }
        self.last = scenario.run.steps - 1
        self._states: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] = {}
        self._proxy: dict[int, ProxyStep] = {}
        self._state_key = {names.state(run_id, a.id): a.id for a in scenario.agents}
        self._step_key = names.proxy_step(run_id)
        self._dec_state = msgspec.json.Decoder(State)
        self._dec_step = msgspec.json.Decoder(ProxyStep)
        self._next_ns = -1  # log time from which the next step may be chosen
        self._gap_ns = round(1e9 / min(SCENE_HZ, AGENT_STEPS_HZ / self.n_agents))
        self._newest = -1  # the newest step chosen
        self.scenes = self.formations = 0

    def _chosen(self, step: int, log_ns: int) -> bool:
        """Whether `step` is derived: at most SCENE_HZ steps per second of log time (fewer for
        a large fleet), chosen at
        the first message of a step (no decoding for the others), and always the last."""
        if step in self._states:
            return True
        if step == self.last or (step > self._newest and log_ns >= self._next_ns):
            self._states[step] = {}
            self._newest = step
            self._next_ns = log_ns + self._gap_ns
            if len(self._states) > PENDING:  # steps that never completed (a dead agent)
                for k in sorted(self._states)[: len(self._states) - PENDING]:
                    del self._states[k]
                    self._proxy.pop(k, None)
            return True
        return False

    def wants(self, key: str) -> bool:
        """Whether :meth:`feed` reads the messages on `key` (the others need not be fed)."""
        return key in self._state_key or key == self._step_key

    def feed(self, key: str, payload: bytes, log_ns: int) -> list[tuple[str, bytes]]:
        """The derived (topic, payload) pairs this message completes (mostly none)."""
        is_state = key in self._state_key
        if not is_state and key != self._step_key:
            return []
        step = _step_of(payload)
        if step is None or not self._chosen(step, log_ns):
            return []
        try:
            if is_state:
                s = self._dec_state.decode(payload)
                if len(s.x) != self.scenario.dynamics.n:
                    return []
                self._states[step][s.agent] = (vector(s.x), vector(s.z))
            else:
                self._proxy[step] = self._dec_step.decode(payload)
        except msgspec.DecodeError:
            return []
        have = self._states[step]
        if len(have) < self.n_agents or step not in self._proxy:
            return []
        del self._states[step]
        return self._derive(step, have, self._proxy.pop(step), log_ns)

    def _derive(self, step: int, have: dict, proxy: ProxyStep, ns: int) -> list[tuple[str, bytes]]:
        x = np.array([have[i][0] for i in range(self.n_agents)])
        z = np.array([have[i][1] for i in range(self.n_agents)])
        attacked = [0] * self.n_agents
        for r in proxy.attacked:
            if 0 <= r < self.n_agents:
                attacked[r] = 1
        e = formation_errors(z, self.offsets)
        mean = float(consensus_error(z, self.offsets)) if len(e) else 0.0
        errors = [float(v) if math.isfinite(v) else None for v in e]
        rec = Formation(step, errors, mean if math.isfinite(mean) else None, attacked)
        out = [(names.FORMATION_TOPIC, encode(rec))]
        self.formations += 1
        scene = self._scene(step, x, proxy, attacked, ns)
        if scene is not None:
            out.append((names.SCENE_TOPIC, scene))
            self.scenes += 1
        return out

    def _scene(self, step: int, x: np.ndarray, proxy: ProxyStep, attacked: list[int], ns: int):
        with np.errstate(over="ignore", invalid="ignore"):
            p = (x - x[:1])[:, self.comps]
        shape = self.offsets[1:][:, self.comps]
        pts = np.vstack([p, shape])
        if not np.isfinite(pts).all():
            return None  # JSON numbers only: a diverged step has no scene
        extent = max(float(np.max(pts.max(axis=0) - pts.min(axis=0))), 1e-9)
        size = 0.06 * extent
        p, shape = p.tolist(), shape.tolist()  # Python floats for the encoder
        ents = []
        for i in range(self.n_agents):
            c = LEADER if i == 0 else ATTACKED if attacked[i] else FOLLOWER
            sphere = {"pose": _pose(*p[i]), "size": {"x": size, "y": size, "z": size}}
            label = "leader 0" if i == 0 else f"agent {i}"
            text = {
                "pose": _pose(p[i][0], p[i][1] + 1.2 * size),
                "billboard": True,
                "font_size": 14.0,
                "scale_invariant": True,
                "color": _colour((0.1, 0.1, 0.1, 1.0)),
                "text": label,
            }
            ents.append(
                _entity(
                    ns, f"agent/{i}", step, spheres=[{**sphere, "color": _colour(c)}], texts=[text]
                )
            )
        ring = [
            {"pose": _pose(*q), "size": {"x": 1.2 * size, "y": 1.2 * size, "z": 1.2 * size},
             "color": _colour(SHAPE)}
            for q in shape
        ]  # fmt: skip
        ents.append(_entity(ns, "formation", step, spheres=ring))
        if proxy.dropped_edges is not None:
            dropped = {(s, r) for s, r in proxy.dropped_edges}
        else:  # receiver scope: every in-edge of an attacked receiver
            dropped = {(s, r) for r in proxy.attacked for s in self.in_edges.get(r, ())}
        points, colours = [], []
        for s, r in self.edges:
            c = _colour(DROPPED if (s, r) in dropped else DELIVERED)
            for a in (s, r):
                points.append({"x": p[a][0], "y": p[a][1], "z": 0.0})
                colours.append(c)
        lines = [
            {
                "type": 2,  # LINE_LIST: segments 0-1, 2-3, ...
                "pose": _pose(0.0, 0.0),
                "thickness": 2.0,
                "scale_invariant": True,
                "points": points,
                "color": _colour(DELIVERED),
                "colors": colours,
                "indices": [],
            }
        ]
        ents.append(_entity(ns, "graph", step, lines=lines))
        return msgspec.json.encode({"deletions": [], "entities": ents})
