"""Bring your own attacker: the public plug-in interface for adversaries (docs/attackers.md).

A scenario names an attacker class of its own, as it names a controller:

    [[attack.plugin]]
    attacker = "my_attackers.py:InnovationJammer"  # a file next to the scenario, or "pkg.mod:Cls"
    sees = "packets"          # "nothing" | "packets" | "truth" (an omniscient bound)
    targets = [3, 4]          # receivers, or scope = "link" with links = [[1, 2]]
    max_burst = 2             # the bound the framework enforces (default: [attack].max_burst)
    budget = {kappa = 3, T = 4.0}   # optional duration budget, as [[attack.budget]]
    [attack.plugin.params]    # keyword arguments of the class
    threshold = 0.3

The class is built once per run as ``cls(ctx, **params)`` with a frozen :class:`AttackerContext`
and asked once per step ``decide(view) -> AttackAction`` with an :class:`AttackView`. The
action asks, per unit (targeted receiver or link, in ``ctx.units`` order), to drop; a class
that declares ``deception = True`` may add an injection to the x^ of the packets on a unit.
The framework, not the plug-in, keeps the action inside the declared budget
(testudo.agents.plugin_attack): what was asked and what was done both go on the record.

This module is layer 1 (numpy only): the loader's checks, the types, the checked call.
"""

from __future__ import annotations

import abc
import copy
import dataclasses
import inspect
import types
from collections.abc import Mapping
from typing import Any, Literal, NamedTuple

import numpy as np

from testudo.model.attack_config import NonNeg, NonNegInt, Positive, Reach, _Reach, _reach
from testudo.model.attack_reach import claim_name
from testudo.model.controller import ControllerSpec, check_signature, frozen_value, load_class
from testudo.model.controller import one_line as _one_line
from testudo.model.errors import AttackerError, ScenarioError
from testudo.model.schema import Table

KIND = "plugin"
Sees = Literal["nothing", "packets", "truth"]
SEES: tuple[str, ...] = ("nothing", "packets", "truth")


class RawPluginBudget(Table, kw_only=True):
    """The raw `budget` table of an [[attack.plugin]]: a duration budget as in
    [[attack.budget]] (kappa, T)."""

    kappa: NonNeg
    T: Positive


class RawPlugin(_Reach, kw_only=True):
    """The raw [[attack.plugin]] table: the attacker class, what it sees, its reach, its
    burst bound and budget, and the class's keyword arguments (`params`)."""

    attacker: str
    sees: str = "nothing"  # checked by hand: the message names the three values
    max_burst: NonNegInt | None = None
    budget: RawPluginBudget | None = None
    params: dict[str, Any] | None = None


AttackerSpec = ControllerSpec  # the same record of a plug-in class: ref, class, params, source


@dataclasses.dataclass(frozen=True, eq=False)
class PluginAttack:
    """One validated [[attack.plugin]] table.

    Attributes:
        name: the model's name (live commands and the record use it).
        reach: its receivers or links, steps [start, stop).
        spec: the class, its params and its file's source.
        sees: "nothing", "packets" or "truth".
        max_burst: d, the longest run of consecutive dropped steps per unit the framework allows.
        kappa, T: the duration budget (attacked steps <= kappa + length / T in every window),
            or None.
        own_burst: max_burst was the table's own (False: [attack].max_burst's, which a sweep
            over d then moves too).
    """

    name: str
    reach: Reach
    spec: AttackerSpec
    sees: Sees
    max_burst: int
    kappa: float | None = None
    T: float | None = None
    own_burst: bool = False

    @property
    def deception(self) -> bool:
        """The class declares ``deception = True``: its actions may inject."""
        return bool(getattr(self.spec.cls, "deception", False))

    @property
    def omniscient(self) -> bool:
        """sees = "truth": the attacker knows the true states, an omniscient bound."""
        return self.sees == "truth"


def build_plugins(
    path: str,
    raws: tuple[RawPlugin, ...],
    followers: tuple[int, ...],
    edges: set[tuple[int, int]],
    default_burst: int,
    taken: set[str],
    *,
    sources: Mapping[str, str] | None = None,
) -> tuple[PluginAttack, ...]:
    """The validated plug-in attackers; ScenarioError names the file and the key.

    Args:
        path: the scenario file.
        raws: the [[attack.plugin]] tables.
        followers, edges: the scenario's follower ids and directed edges.
        default_burst: [attack].max_burst, the default bound.
        taken: the other models' names (a name is one model's).
        sources: ref -> the source text of its file, when the scenario came over the network.
    """
    seen = set(taken)
    out = []
    for i, raw in enumerate(raws):
        key = f"attack.{KIND}[{i}]"
        name = claim_name(path, key, raw.name or f"{KIND}[{i}]", seen)
        if raw.sees not in SEES:
            raise ScenarioError(f"{path}: {key}.sees: {raw.sees!r} is not one of {', '.join(SEES)}")
        reach = _reach(path, key, raw, followers, edges)
        source = None if sources is None else sources.get(raw.attacker)
        spec = load_attacker(path, key, raw.attacker, raw.params, source=source)
        d = default_burst if raw.max_burst is None else raw.max_burst
        kappa, T = (None, None) if raw.budget is None else (raw.budget.kappa, raw.budget.T)
        own = raw.max_burst is not None
        out.append(PluginAttack(name, reach, spec, raw.sees, d, kappa, T, own))  # type: ignore[arg-type]
    return tuple(out)


def load_attacker(
    path: str, key: str, ref: str, params: Mapping[str, Any] | None, *, source: str | None = None
) -> AttackerSpec:
    """Check and import the attacker `ref` of the scenario at `path` (key `key`): the file,
    the class, its decide(view) method, and params that fit its signature."""
    cls, source, source_name = load_class(path, f"{key}.attacker", ref, source=source)
    if not callable(getattr(cls, "decide", None)):
        raise ScenarioError(f"{path}: {key}.attacker: {cls.__name__} has no decide(view) method")
    batch = inspect.getattr_static(cls, "decide_batch", None)
    if batch is not None and not isinstance(batch, staticmethod | classmethod):
        raise ScenarioError(
            f"{path}: {key}.attacker: {cls.__name__}.decide_batch must be a staticmethod or "
            "classmethod taking (attackers, views)"
        )
    if inspect.isabstract(cls):
        missing = ", ".join(sorted(cls.__abstractmethods__))
        raise ScenarioError(f"{path}: {key}.attacker: {cls.__name__} leaves abstract: {missing}")
    kwargs = dict(params or {})
    check_signature(path, cls, kwargs, key=f"{key}.attacker", params_key=f"{key}.params",
                    context="AttackerContext")  # fmt: skip
    frozen = tuple((k, frozen_value(v)) for k, v in kwargs.items())
    return AttackerSpec(ref, cls, frozen, source, source_name)


def with_max_burst(plugins: tuple[PluginAttack, ...], d: int) -> tuple[PluginAttack, ...]:
    """The plug-ins with [attack].max_burst changed to d: those without their own bound take it."""
    return tuple(p if p.own_burst else dataclasses.replace(p, max_burst=d) for p in plugins)


@dataclasses.dataclass(frozen=True)
class PluginSummary:
    """A plug-in attacker as `check` reports it (one row of its `attackers` in --json).

    Attributes:
        name: the model's name.
        attacker: the class's reference ("file.py:Cls" or "pkg.mod:Cls").
        class_name: the class's name (the JSON key "class").
        params: the class's keyword arguments as plain JSON values, read-only; open-ended:
            their keys are the plug-in's own.
        sees: "nothing", "packets" or "truth".
        omniscient: sees = "truth", an omniscient bound.
        max_burst: d, the longest run of dropped steps per unit the framework allows.
        kappa, T: the duration budget, or None (the JSON's budget: {kappa, T} or null).
    """

    name: str
    attacker: str
    class_name: str
    params: Mapping[str, object]
    sees: str
    omniscient: bool
    max_burst: int
    kappa: float | None = None
    T: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "params", types.MappingProxyType(copy.deepcopy(dict(self.params))))

    def to_json(self) -> dict[str, object]:
        """The row as plain JSON values (a copy)."""
        return {
            "name": self.name,
            "attacker": self.attacker,
            "class": self.class_name,
            "params": copy.deepcopy(dict(self.params)),
            "sees": self.sees,
            "omniscient": self.omniscient,
            "max_burst": self.max_burst,
            "budget": None if self.kappa is None else {"kappa": self.kappa, "T": self.T},
        }


def plugin_figures(p: PluginAttack) -> PluginSummary:
    """A plug-in attacker as `check` and `analyze` report it.

    Args:
        p: the validated [[attack.plugin]] table.
    """
    return PluginSummary(
        name=p.name,
        attacker=p.spec.ref,
        class_name=p.spec.name,
        params=p.spec.plain_params,
        sees=p.sees,
        omniscient=p.omniscient,
        max_burst=p.max_burst,
        kappa=p.kappa,
        T=p.T,
    )


def plugin_line(p: PluginAttack) -> str:
    """One line naming a plug-in attacker, its sight and the bounds the framework holds it to;
    sees = "truth" is said to be an omniscient bound."""
    budget = "" if p.kappa is None else f" and at most {p.kappa:g} + t/{p.T:g} attacked steps"
    omni = " (OMNISCIENT BOUND: it sees the true states)" if p.omniscient else ""
    return (
        f"attacker {p.name}: {p.spec.name} ({p.spec.ref}), sees {p.sees}{omni}; held to bursts "
        f"of at most {p.max_burst}{budget}"
    )


# ---------------------------------------------------------------------------------------------
# The interface.


@dataclasses.dataclass(frozen=True, eq=False)
class AttackerContext:
    """What an attacker knows for the whole run (built once per run and plug-in).

    Attributes:
        name: the model's name.
        scenario: the loaded scenario (testudo.model.scenario.Scenario, read-only arrays).
        sees: "nothing", "packets" or "truth".
        scope: "receiver" or "link".
        units: the action's units in order: receiver ids, or (sender, receiver) pairs.
        links: the directed edges (sender, receiver) the attacker reaches: the in-edges of its
            receivers, or its links (what `packets` covers).
        max_burst: d, the enforced bound on consecutive dropped steps per unit.
        budget: (kappa, T) of the enforced duration budget, or None.
        run: the Monte Carlo run index (0 for `testudo run`).
        rng: the attacker's own generator (testudo.agents.noise, stream PLUGIN), seeded from
            the scenario's seed, the run and the plug-in's index: draw every random number
            from it, so that every driver gives the same numbers.
        bernoulli: one generator per unit: the very stream the built-in Bernoulli DoS chain of
            that unit draws from (ATTACK or LINK), to replay the paper's attack exactly. With
            [attack] probability > 0 on the same units, the two are the same draws.
    """

    name: str
    scenario: Any  # testudo.model.scenario.Scenario (which imports this module: no cycle)
    sees: Sees
    scope: Literal["receiver", "link"]
    units: tuple
    links: tuple[tuple[int, int], ...]
    max_burst: int
    budget: tuple[float, float] | None
    run: int
    rng: np.random.Generator
    bernoulli: tuple[np.random.Generator, ...]

    @property
    def n(self) -> int:
        """The state dimension (an injection's width)."""
        return int(self.scenario.dynamics.n)


class PacketView(NamedTuple):
    """One packet of this step as it crosses the proxy (before any attack changes it).

    Attributes:
        sender: j.
        step: the packet's step (this step).
        x_hat: x^_j(k|k) (read-only).
        u: u_j(k-1) (read-only).
    """

    sender: int
    step: int
    x_hat: np.ndarray
    u: np.ndarray


class AttackView(NamedTuple):
    """What the attacker sees at step k (immutable).

    Attributes:
        step: k.
        packets: sender -> its packet of step k, for the senders on ctx.links whose packet
            came; None unless sees is "packets" or "truth".
        truth: [agent, n] the true states x(k); None unless sees is "truth".
        asked: [k, unit] bool, the drops the attacker asked for at steps 0..k-1 (read-only).
        done: [k, unit] bool, the drops done after the budget's clipping (read-only).
        truth_step: [agent] int, the step of each row of `truth` (k in `simulate` and
            lockstep; in real time the newest state the proxy had, -1 for none yet: NaN
            row); None when truth is.
    """

    step: int
    packets: Mapping[int, PacketView] | None
    truth: np.ndarray | None
    asked: np.ndarray
    done: np.ndarray
    truth_step: np.ndarray | None = None


class AttackAction(NamedTuple):
    """The attacker's decision of one step.

    Attributes:
        drop: [unit] bool, drop the unit's packets of this step (ctx.units order).
        inject: [unit, n] added to x^ of every packet on the unit, or None; only for a class
            that declares ``deception = True``.
    """

    drop: np.ndarray
    inject: np.ndarray | None = None


class Attacker(abc.ABC):
    """The interface (subclassing is optional: any class with these two methods works)."""

    deception: bool = False  # True: decide() may return an injection

    def __init__(self, ctx: AttackerContext) -> None:
        self.ctx = ctx

    @abc.abstractmethod
    def decide(self, view: AttackView) -> AttackAction:
        """The action of step view.step: deterministic, no I/O, randomness only from ctx.rng."""


# ---------------------------------------------------------------------------------------------
# Running: every driver calls these (through testudo.agents.plugin_attack), so all fail alike.


def build_attacker(spec: AttackerSpec, ctx: AttackerContext) -> Any:
    """cls(ctx, **params); a failure is one AttackerError line naming the class."""
    try:
        return spec.cls(ctx, **spec.kwargs)
    except Exception as exc:
        raise AttackerError(f"{spec.name} ({ctx.name}): __init__ raised {_one_line(exc)}") from None


def checked_decide(
    attacker: Any, view: AttackView, ctx: AttackerContext
) -> tuple[np.ndarray, np.ndarray | None]:
    """attacker.decide(view) as ([unit] bool drops, [unit, n] float injection or None), or one
    AttackerError line naming the class, the model and the step."""
    where = f"{type(attacker).__qualname__} ({ctx.name}): step {view.step}"
    try:
        action = attacker.decide(view)
    except Exception as exc:
        raise AttackerError(f"{where}: decide() raised {_one_line(exc)}") from None
    return _checked_action(attacker, action, ctx, where)


def vectorised(cls: type) -> bool:
    """The class declares a vectorised ``decide_batch(attackers, views)`` (a classmethod or
    staticmethod) that the batched engine may call; a class with deception has none."""
    return callable(getattr(cls, "decide_batch", None)) and not getattr(cls, "deception", False)


def checked_decide_batch(
    attackers: list[Any], views: list[AttackView], ctxs: list[AttackerContext]
) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """``type(attackers[0]).decide_batch(attackers, views)``: the actions of every run's
    instance at once, each checked as checked_decide checks one (AttackerError: one line
    naming the class, the model and the step)."""
    cls, step = type(attackers[0]), views[0].step
    where = f"{cls.__qualname__} ({ctxs[0].name}): step {step}"
    try:
        actions = list(cls.decide_batch(attackers, views))
    except Exception as exc:
        raise AttackerError(f"{where}: decide_batch() raised {_one_line(exc)}") from None
    if len(actions) != len(attackers):
        raise AttackerError(
            f"{where}: decide_batch() returned {len(actions)} actions for {len(attackers)} runs"
        )
    return [_checked_action(a, act, c, f"{where} (run {c.run})")
            for a, act, c in zip(attackers, actions, ctxs, strict=True)]  # fmt: skip


def _checked_action(
    attacker: Any, action: Any, ctx: AttackerContext, where: str
) -> tuple[np.ndarray, np.ndarray | None]:
    units = len(ctx.units)
    if not isinstance(action, AttackAction):
        raise AttackerError(f"{where}: decide() returned {type(action).__name__}, not AttackAction")
    drop = np.asarray(action.drop)
    if drop.shape != (units,) or not (
        drop.dtype == bool or np.isin(drop, (0, 1)).all()  # 0/1 integers are fine too
    ):
        raise AttackerError(
            f"{where}: decide() returned drop of shape {drop.shape} ({drop.dtype}), expected "
            f"({units},) bool"
        )
    inject = action.inject
    if inject is None:
        return drop.astype(bool), None
    if not bool(getattr(attacker, "deception", False)):
        raise AttackerError(f"{where}: decide() injected, but the class has no deception = True")
    inj = np.array(inject, dtype=float)
    if inj.shape != (units, ctx.n) or not np.isfinite(inj).all():
        raise AttackerError(
            f"{where}: decide() returned inject of shape {inj.shape}, expected ({units}, "
            f"{ctx.n}) finite"
        )
    return drop.astype(bool), inj
