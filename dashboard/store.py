"""What the dashboard knows about a run: filled by Zenoh callbacks, read by the render thread.

Callbacks must never slow the run, so each `on_*` method only decodes a message, writes it into
a ring of the last `history` steps under a lock and bumps `version`; all drawing happens later,
from a :meth:`LiveStore.snapshot`. Every message is kept (frames are dropped, never messages).

Planar positions follow the scenario's `[view]`: with `position = [i, j]` the point is
(x_i, x_j) of the true state x(k) of (1); with `speed_heading = [v, theta]` it is integrated
by forward Euler, p(k) = p(k-1) + dt v(k-1) (cos theta(k-1), sin theta(k-1)), from a start
point of the dashboard's choosing (agent i at (0, -i): the model has no position). A
dashboard that joins late integrates from the first step it sees.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import deque

import numpy as np

from testudo.model.messages import Applied, ProxyStep, State, vector
from testudo.model.scenario import Scenario


@dataclasses.dataclass(frozen=True, eq=False)
class Snapshot:
    """A consistent copy of the store; arrays are [step, agent, ...] over `steps` (ascending)."""

    version: int
    steps: np.ndarray  # steps present in the ring, ascending
    x: np.ndarray  # true state x(k), NaN where not received
    z: np.ndarray  # delay-free state z(k) (3)
    planar: np.ndarray  # [step, agent, 2]
    attacked: np.ndarray  # [step, agent] bool, from proxy/step
    has_proxy: np.ndarray  # [step] bool: a proxy/step record arrived for the step
    latest_step: int  # newest step with any agent state, -1 before the first
    dropped_edges: tuple[tuple[int, int], ...]  # of the newest proxy step
    proxy_step: int  # step of the newest proxy record, -1 before the first
    applied: tuple[tuple[str, Applied], ...]  # (role, record), newest last
    step_rate: float  # steps per second over the last few seconds of arrivals


class LiveStore:
    """The newest `history` steps of a run (thread-safe)."""

    def __init__(self, scenario: Scenario, *, history: int = 2000) -> None:
        self.scenario = scenario
        self.history = history
        n_agents, n = len(scenario.agents), scenario.dynamics.n
        self._lock = threading.Lock()
        self._slot_step = np.full(history, -1, dtype=np.int64)
        self._x = np.full((history, n_agents, n), np.nan)
        self._z = np.full((history, n_agents, n), np.nan)
        self._planar = np.full((history, n_agents, 2), np.nan)
        self._attacked = np.zeros((history, n_agents), dtype=bool)
        self._has_proxy = np.zeros(history, dtype=bool)
        view = scenario.view
        self._kind = view.kind if view is not None else "position"
        self._comps = view.components if view is not None else (0, min(1, n - 1))
        # Forward-Euler integration state per agent (speed_heading): last step, point, state.
        self._int_step = [-1] * n_agents
        self._int_point = [np.array([0.0, -float(i)]) for i in range(n_agents)]
        self._int_state: list[np.ndarray | None] = [None] * n_agents
        self._in_edges = {
            a.id: tuple(s for s, _ in scenario.in_neighbours(a.id)) for a in scenario.agents
        }
        self._dropped: tuple[tuple[int, int], ...] = ()
        self._proxy_step = -1
        self._latest = -1
        self._applied: deque[tuple[str, Applied]] = deque(maxlen=50)
        self._arrivals: deque[tuple[float, int]] = deque(maxlen=200)
        self.version = 0
        self.messages = 0  # every message stored, for tests and the status panel

    def _slot(self, step: int) -> int:
        """The ring slot of `step`, cleared when it held an older step (lock held)."""
        s = step % self.history
        if self._slot_step[s] != step:
            self._slot_step[s] = step
            self._x[s] = self._z[s] = self._planar[s] = np.nan
            self._attacked[s] = False
            self._has_proxy[s] = False
        return s

    def _planar_point(self, agent: int, step: int, x: np.ndarray) -> np.ndarray:
        i, j = self._comps
        if self._kind == "position":
            return np.array([x[i], x[j]])
        prev = self._int_state[agent]
        if prev is not None and step == self._int_step[agent] + 1:
            v, th = prev[i], prev[j]
            self._int_point[agent] = self._int_point[agent] + self.scenario.run.dt * v * np.array(
                [np.cos(th), np.sin(th)]
            )
        self._int_step[agent], self._int_state[agent] = step, x
        return self._int_point[agent]

    def on_state(self, msg: State) -> None:
        """An agent's state record (names.state)."""
        step, agent, n = msg.step, msg.agent, self.scenario.dynamics.n
        if step < 0 or not 0 <= agent < len(self.scenario.agents) or len(msg.x) != n:
            return
        x, z = vector(msg.x), vector(msg.z)
        with self._lock:
            s = self._slot(step)
            self._x[s, agent], self._z[s, agent] = x, z
            self._planar[s, agent] = self._planar_point(agent, step, x)
            if step > self._latest:
                self._latest = step
                self._arrivals.append((time.monotonic(), step))
            self.messages += 1
            self.version += 1

    def on_proxy_step(self, msg: ProxyStep) -> None:
        """The proxy's record of a step (names.proxy_step)."""
        step, attacked = msg.step, msg.attacked
        if msg.dropped_edges is not None:
            dropped = tuple((s, r) for s, r in msg.dropped_edges)
        else:  # receiver scope: every in-edge of an attacked receiver is dropped
            dropped = tuple((s, r) for r in attacked for s in self._in_edges.get(r, ()))
        with self._lock:
            s = self._slot(step)
            self._attacked[s, [r for r in attacked if 0 <= r < self._attacked.shape[1]]] = True
            self._has_proxy[s] = True
            if step >= self._proxy_step:
                self._proxy_step, self._dropped = step, dropped
            self.messages += 1
            self.version += 1

    def bump(self) -> None:
        """Ask for a redraw (the app's own state changed; the callbacks' threads race here)."""
        with self._lock:
            self.version += 1

    def on_applied(self, role: str, msg: Applied) -> None:
        """A command as the proxy or the clock applied it (names.applied)."""
        with self._lock:
            self._applied.append((role, msg))
            self.messages += 1
            self.version += 1

    def snapshot(self) -> Snapshot:
        """A consistent copy of what the store holds, for one frame (taken under its lock)."""
        with self._lock:
            present = np.flatnonzero(self._slot_step >= 0)
            order = present[np.argsort(self._slot_step[present])]
            now = time.monotonic()
            recent = [(t, k) for t, k in self._arrivals if now - t < 3.0]
            rate = 0.0
            if len(recent) >= 2 and recent[-1][0] > recent[0][0]:
                rate = (recent[-1][1] - recent[0][1]) / (recent[-1][0] - recent[0][0])
            return Snapshot(
                version=self.version,
                steps=self._slot_step[order].copy(),
                x=self._x[order].copy(),
                z=self._z[order].copy(),
                planar=self._planar[order].copy(),
                attacked=self._attacked[order].copy(),
                has_proxy=self._has_proxy[order].copy(),
                latest_step=self._latest,
                dropped_edges=self._dropped,
                proxy_step=self._proxy_step,
                applied=tuple(self._applied),
                step_rate=rate,
            )
