"""Scenario files: one TOML file describes a whole experiment.

The loader is the edge of the system. It parses the file, checks every key once (types with
msgspec, testudo/model/schema.py, then shapes and the paper's preconditions by hand) and returns a
frozen, typed :class:`Scenario` whose matrices are read-only numpy arrays. Every problem becomes
one :class:`ScenarioError` line naming the file, the key and what is wrong.

This module holds the Scenario and the two entry points (load_scenario, parse_scenario); the
file's raw tables are in testudo.model.scenario_raw, the frozen parts in
testudo.model.scenario_types and the checks that build them in testudo.model.scenario_load,
all re-exported here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from testudo.model.controller import ControllerSpec
from testudo.model.errors import ScenarioError
from testudo.model.hosts_config import Host, Partition
from testudo.model.scenario_load import find_scenario as find_scenario
from testudo.model.scenario_load import read_file as read_file
from testudo.model.scenario_load import scenario_fields as scenario_fields
from testudo.model.scenario_load import shipped_dir as shipped_dir
from testudo.model.scenario_load import shipped_scenarios as shipped_scenarios
from testudo.model.scenario_raw import COMPENSATION_MODES as COMPENSATION_MODES
from testudo.model.scenario_raw import Compensation as Compensation
from testudo.model.scenario_raw import Count as Count
from testudo.model.scenario_raw import LateRule as LateRule
from testudo.model.scenario_raw import Matrix as Matrix
from testudo.model.scenario_raw import RunMode as RunMode
from testudo.model.scenario_raw import Step as Step
from testudo.model.scenario_raw import Vector as Vector
from testudo.model.scenario_toml import data_of, dumps, merge, same
from testudo.model.scenario_types import MAX_REALTIME_S as MAX_REALTIME_S
from testudo.model.scenario_types import NO_ATTACK as NO_ATTACK
from testudo.model.scenario_types import Agent as Agent
from testudo.model.scenario_types import AttackConfig as AttackConfig
from testudo.model.scenario_types import AttackWindow as AttackWindow
from testudo.model.scenario_types import DetectorConfig as DetectorConfig
from testudo.model.scenario_types import Dynamics as Dynamics
from testudo.model.scenario_types import Edge as Edge
from testudo.model.scenario_types import PeriodicAttack as PeriodicAttack
from testudo.model.scenario_types import RunConfig as RunConfig
from testudo.model.scenario_types import ViewConfig as ViewConfig
from testudo.model.scenario_types import check_span as check_span


@dataclasses.dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario. Agent 0 is the leader, agents 1..N the followers in file order."""

    name: str
    description: str
    path: str
    text: str
    run: RunConfig
    dynamics: Dynamics
    leader_input: np.ndarray
    agents: tuple[Agent, ...]
    edges: tuple[Edge, ...]
    attack: AttackConfig
    view: ViewConfig | None
    compensation: Compensation
    state_names: tuple[str, ...] | None = None  # [view] state_names, one per component of x
    controller: ControllerSpec | None = None  # [protocol] controller; None: the paper's (9)
    detector: DetectorConfig = dataclasses.field(default_factory=lambda: DetectorConfig())
    hosts: tuple[Host, ...] = ()  # [[hosts]]: honoured by `testudo run --hosts`
    partitions: tuple[Partition, ...] = ()  # [[attack.partition]] (needs hosts)

    @property
    def state_labels(self) -> tuple[str, ...]:
        """A name per state component: [view] state_names, else "x[c]" (plots, tables)."""
        if self.state_names is not None:
            return self.state_names
        return tuple(f"x[{c}]" for c in range(self.dynamics.n))

    @property
    def n_followers(self) -> int:
        """N, the number of followers (every agent but the leader)."""
        return len(self.agents) - 1

    @property
    def agent_ids(self) -> tuple[int, ...]:
        """Every agent's id, 0 (the leader) to N."""
        return tuple(a.id for a in self.agents)

    @property
    def adjacency(self) -> np.ndarray:
        """a_ij for followers (N x N, row i receives from column j), as in (9)."""
        n = self.n_followers
        a = np.zeros((n, n))
        for e in self.edges:
            if e.sender > 0:
                a[e.receiver - 1, e.sender - 1] = e.weight
        return a

    @property
    def leader_weights(self) -> np.ndarray:
        """b_i: the weight with which follower i hears the leader (0 when it does not)."""
        b = np.zeros(self.n_followers)
        for e in self.edges:
            if e.sender == 0:
                b[e.receiver - 1] = e.weight
        return b

    def in_neighbours(self, receiver: int) -> tuple[tuple[int, float], ...]:
        """(sender, weight) pairs that `receiver` listens to, sorted by sender id."""
        return tuple(sorted((e.sender, e.weight) for e in self.edges if e.receiver == receiver))

    def with_overrides(self, *, steps: int | None = None, seed: int | None = None) -> Scenario:
        """The scenario with another run length or seed (the command line's --steps, --seed).

        Args:
            steps: the run's steps, at least 1 (None: the file's).
            seed: the run's seed (None: the file's).

        Raises:
            ScenarioError: fewer than one step, or a real-time span beyond int64 nanoseconds.
        """
        run = dataclasses.replace(
            self.run,
            steps=self.run.steps if steps is None else steps,
            seed=self.run.seed if seed is None else seed,
        )
        if run.steps < 1:
            raise ScenarioError(f"{self.path}: run.steps: must be at least 1, got {run.steps}")
        check_span(self.path, run)
        return dataclasses.replace(self, run=run)

    def as_realtime(self) -> Scenario:
        """The scenario in real-time mode (`simulate --realtime`), its deadline and late rule
        as the file gives them."""
        run = dataclasses.replace(self.run, mode="realtime")
        check_span(self.path, run)
        return dataclasses.replace(self, run=run)

    def dos_only(self) -> Scenario:
        """The scenario less its injections, replays, plug-in attackers and detector: the
        network of the built-in DoS models alone (what the closed forms and the batched
        engine's estimates cover)."""
        attack = dataclasses.replace(self.attack, inject=(), replay=(), plugin=())
        return dataclasses.replace(self, attack=attack, detector=DetectorConfig())

    # -- built and changed from Python: through TOML text, so validated like a file --------

    @classmethod
    def from_arrays(
        cls,
        *,
        A: Any,
        B: Any,
        C: Any,
        Q: Any,
        R: Any,
        leader_x0: Any,
        follower_x0: Any,
        gains: Any,
        edges: Any,
        input_delay: int = 0,
        output_delay: int = 0,
        P0: Any = None,
        leader_input: Any = 0.0,
        offsets: Any = None,
        steps: int = 200,
        dt: float = 0.1,
        seed: int = 1,
        name: str = "from-arrays",
        description: str | None = None,
        attack: dict[str, Any] | None = None,
        protocol: dict[str, Any] | None = None,
        view: dict[str, Any] | None = None,
        path: str | Path | None = None,
    ) -> Scenario:
        """A scenario from numpy arrays, validated like a file (one-line ScenarioError).

        The model (1): x(k+1) = A x(k) + B u(k - input_delay) + w, w ~ N(0, Q), and
        y(k) = C x(k - output_delay) + v, v ~ N(0, R). Agent 0 is the leader (`leader_x0`,
        `leader_input`); follower i (1..N) starts at follower_x0[i-1] with gain gains[i-1]
        (m x n) and formation offset offsets[i-1]. `edges`: (sender, receiver) or (sender,
        receiver, weight) pairs. `attack`, `protocol` and `view` are their TOML tables as
        dictionaries (docs/scenarios.md), e.g. attack={"probability": 0.3, "max_burst": 2}.
        `path` names the scenario in errors (default "<from_arrays>") and anchors a relative
        [protocol] controller file, as a file's own path does.
        """
        x0s = np.asarray(follower_x0, dtype=float)
        followers = [{"x0": x0, "gain": G} for x0, G in zip(x0s, gains, strict=False)]
        if len(followers) != max(len(x0s), len(gains)):
            raise ScenarioError(
                f"<from_arrays>: gains: {len(gains)} gains for {len(x0s)} followers' x0"
            )
        for f, off in zip(followers, [] if offsets is None else offsets, strict=False):
            f["offset"] = off
        data = {
            "name": name,
            "description": description,
            "run": {"steps": steps, "dt": dt, "seed": seed},
            "dynamics": {"A": A, "B": B, "C": C, "input_delay": input_delay,
                         "output_delay": output_delay, "Q": Q, "R": R, "P0": P0},
            "leader": {"x0": leader_x0, "input": leader_input},
            "followers": followers,
            "topology": {"edges": edges},
            "attack": attack,
            "protocol": protocol,
            "view": view,
        }  # fmt: skip
        return parse_scenario(dumps(data), "<from_arrays>" if path is None else str(path))

    def replace(self, **changes: Any) -> Scenario:
        """A copy with TOML keys changed, validated like a file (one-line ScenarioError).

        Each keyword is a top-level key of the file: a dictionary updates that table key by
        key (`attack={"max_burst": 4}` keeps the attack's other keys), None removes it, any
        other value replaces it (`followers=[...]`, `name="x"`).
        """
        data = merge(data_of(self), changes)
        try:  # self.path still anchors a relative controller file
            return parse_scenario(dumps(data), self.path)
        except ScenarioError as exc:
            said = str(exc).removeprefix(f"{self.path}: ")
            raise ScenarioError(f"{self.path} (replaced): {said}") from None

    def to_toml(self) -> str:
        """The scenario as TOML text (comments dropped) that loads back equal to it."""
        text = dumps(data_of(self))
        if not parse_scenario(text, self.path).equals(self):
            raise ScenarioError(
                f"{self.path}: to_toml: this scenario was changed in a way TOML cannot say "
                "(use scenario.replace to change it)"
            )
        return text

    def equals(self, other: object) -> bool:
        """Every field equal (arrays element by element), where it came from aside."""
        return isinstance(other, Scenario) and same(self, other)


def load_scenario(path: str | Path, *, realtime: bool = False) -> Scenario:
    """Read and validate a scenario file (or a shipped scenario's name, see find_scenario);
    raises ScenarioError with one line on any problem. `realtime`: as parse_scenario."""
    p = find_scenario(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"{p}: no such scenario file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{p}: cannot read: {exc}") from None
    return parse_scenario(text, str(p), realtime=realtime)


def parse_scenario(
    text: str,
    path: str = "<scenario>",
    *,
    controller_source: str | None = None,
    realtime: bool = False,
    attacker_sources: Mapping[str, str] | None = None,
) -> Scenario:
    """Validate scenario TOML text; `path` names it in error messages (and anchors a relative
    [protocol] controller file). `controller_source`: that file's text, when the scenario
    came over the network (testudo.network.role) and the file may not exist here;
    `attacker_sources` the same for its [[attack.plugin]] files (ref -> text).
    `realtime`: run.mode = "realtime" whatever the file says (`--realtime` on the command
    line), applied before the file is validated, so that a lockstep file's real-time
    faults ([[attack.latency]], [[attack.stall]]) are accepted; the text stays the file's."""
    raw = read_file(text, path, realtime=realtime)
    return Scenario(**scenario_fields(raw, text, path, controller_source, attacker_sources))
