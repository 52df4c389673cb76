"""Bring your own controller: the public plug-in interface (docs/controllers.md).

A follower's input u_i(k) comes from a controller object. The paper's protocol (9) is one
(testudo.agents.protocol.PaperProtocol, the default); a scenario names another with

    [protocol]
    controller = "my_controllers.py:Proportional"   # a file next to the scenario, or "pkg.mod:Cls"
    [protocol.params]                               # keyword arguments of the class
    k = 0.5

The class is built once per follower as ``cls(ctx, **params)`` with a frozen
:class:`ControllerContext`, and asked once per step ``control(obs) -> u_i(k)`` with a frozen
:class:`Observation`. Subclassing :class:`Controller` is optional: any class with these two
methods works. The scenario loader checks the reference once, at load (:func:`load_controller`):
the file exists, the class imports and has `control`, and the params fit its signature.

This module is layer 1 (it sits below the maths, testudo.agents, which builds the contexts and
the observations), and it stays light: numpy only.
"""

from __future__ import annotations

import abc
import dataclasses
import hashlib
import importlib
import inspect
import math
import os
import socket
import sys
import types
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from testudo.model.errors import ControllerError, ScenarioError

KEY = "protocol.controller"
PARAMS_KEY = "protocol.params"


@dataclasses.dataclass(frozen=True, eq=False)
class ControllerContext:
    """What a follower's controller knows for the whole run (built once per follower).

    Attributes:
        agent: i, the follower this controller drives (1..N).
        scenario: the loaded scenario (testudo.model.scenario.Scenario).
        A, B: the plant (1); B_bar, C_bar: the delay-free model (3)-(5).
        gain: G_i from the scenario file (None when the file gives none).
        offset: f_i, the follower's formation offset.
        neighbours: ((j, weight), ...) in the scenario's order (by sender id), the leader as
            j = 0 at weight b_i when i hears it.
        leader_input: u_0 (zero in the simulator's leader frame, where it cancels).
        dt: the step length in seconds.
        run: the Monte Carlo run index (0 for `testudo run` and a single simulation).
        seed: the controller's own seed (testudo.agents.noise, stream CONTROLLER), distinct
            per (scenario seed, run, agent): seed the controller's one generator with it
            (numpy's default_rng), so that run and simulate stay equal.
    """

    agent: int
    scenario: Any  # testudo.model.scenario.Scenario (which imports this module: no cycle)
    A: np.ndarray
    B: np.ndarray
    B_bar: np.ndarray
    C_bar: np.ndarray
    gain: np.ndarray | None
    offset: np.ndarray
    neighbours: tuple[tuple[int, float], ...]
    leader_input: np.ndarray
    dt: float
    run: int
    seed: int

    @property
    def m(self) -> int:
        """The input dimension: control() returns shape (m,)."""
        return self.B.shape[1]

    @property
    def n(self) -> int:
        """The state dimension."""
        return self.A.shape[0]


class NeighbourView(NamedTuple):
    """One in-neighbour j as follower i sees it at step k (immutable).

    Attributes:
        id: j (0 is the leader).
        weight: a_ij, or b_i for the leader.
        offset: f_j (zero for the leader).
        x_hat: what (9) would use: the delivered x^_j, predicted forward by its age (7) when it
            is late or was not delivered, as the scenario's compensation mode says; None when
            j was never heard from or is lost.
        age: k minus the send step of the newest packet used (0 when delivered fresh this
            step); None when never heard from.
        delivered: a packet of j arrived at this step (and was newer than any used before).
        lost: the network reported j dead for good (x_hat is None).
    """

    id: int
    weight: float
    offset: np.ndarray
    x_hat: np.ndarray | None
    age: int | None
    delivered: bool
    lost: bool


class Observation(NamedTuple):
    """What follower i knows at step k, after its filter update (immutable; timing:
    docs/controllers.md). Named tuples, not frozen dataclasses: one of each per follower and
    step, and a tuple is built in a third of the time.

    Attributes:
        step: k.
        x_hat: x^_i(k|k), the follower's own filter estimate (read-only).
        leader_input: u_0(k).
        neighbours: a NeighbourView per entry of ControllerContext.neighbours, in that order.
    """

    step: int
    x_hat: np.ndarray
    leader_input: np.ndarray
    neighbours: tuple[NeighbourView, ...]


class Controller(abc.ABC):
    """The interface (subclassing is optional: any class with these two methods works)."""

    def __init__(self, ctx: ControllerContext) -> None:
        self.ctx = ctx

    @abc.abstractmethod
    def control(self, obs: Observation) -> np.ndarray:
        """u_i(k), shape (m,): deterministic, no I/O, randomness only from ctx.seed."""


# ---------------------------------------------------------------------------------------------
# Loading: the scenario loader's part (one line per problem, naming the file and the key).


@dataclasses.dataclass(frozen=True, eq=False)
class ControllerSpec:
    """A validated [protocol] controller: the class, its params, and its source text.

    Attributes:
        ref: the reference as the file writes it ("file.py:Class" or "pkg.mod:Class").
        cls: the class itself.
        params: [protocol.params] as (name, value) pairs in file order (lists as tuples).
        source: the source text of the controller's file (it travels with the run and goes
            into the record); "" when a module's source cannot be found.
        source_name: the file's name (the record's attachment name).
    """

    ref: str
    cls: type
    params: tuple[tuple[str, Any], ...]
    source: str
    source_name: str

    @property
    def name(self) -> str:
        """The controller class's qualified name."""
        return self.cls.__qualname__

    @property
    def kwargs(self) -> dict[str, Any]:
        """The params, as keyword arguments of the class."""
        return dict(self.params)

    @property
    def plain_params(self) -> dict[str, Any]:
        """The params as plain JSON values (tables as dicts, arrays as lists)."""
        return {k: thawed_value(v) for k, v in self.params}

    @property
    def is_file(self) -> bool:
        """Whether the class comes from a .py file (recorded with the run), not a module."""
        return _split(self.ref)[0].endswith(".py")

    def __reduce__(self) -> tuple:
        """A file's controller travels by its source, as to an agent on another host: the
        process that unpickles it (a worker of a study, testudo.api.tasks) runs that text
        again (:func:`spec_from_source`); a module's travels by reference."""
        if not (self.is_file and self.source):
            return (ControllerSpec, (self.ref, self.cls, self.params, self.source,
                                     self.source_name))  # fmt: skip
        file = getattr(sys.modules.get(self.cls.__module__), "__file__", None) or self.source_name
        params = tuple((k, thawed_value(v)) for k, v in self.params)
        where = (file, self.ref, self.cls.__qualname__, params, self.source, self.source_name)
        return (spec_from_source, where)


class _Unloadable:
    """Stands for a controller whose file fails to load in this process (a worker): building
    it raises that one line, so the task fails with it rather than the unpickling (which an
    executor may not report)."""

    said = ""

    def __init__(self, ctx: Any, **params: Any) -> None:
        raise ScenarioError(self.said)

    def control(self, obs: Any) -> Any:
        raise ScenarioError(self.said)


def spec_from_source(
    file: str, ref: str, qualname: str, params: tuple, source: str, source_name: str
) -> ControllerSpec:
    """A ControllerSpec sent to another process, its file's module run again from `source`;
    where that fails, the controller raises one ScenarioError line naming this worker (host
    and pid) and the file when it is built."""
    try:
        module = _module_from_source(Path(file), source)
        cls = module
        for part in qualname.split("."):
            cls = getattr(cls, part)
    except Exception as exc:
        said = (f"worker {socket.gethostname()} (pid {os.getpid()}): {file}: the controller "
                f"fails to load there: {one_line(exc)}")  # fmt: skip
        cls = type(qualname.rpartition(".")[2], (_Unloadable,), {"said": said})
    frozen = tuple((k, frozen_value(v)) for k, v in params)
    return ControllerSpec(ref, cls, frozen, source, source_name)  # type: ignore[arg-type]


def describe(spec: ControllerSpec | None) -> str:
    """A controller's name for tables and the dashboard: class(params), or the built-in (9)."""
    if spec is None:
        return "(9) built-in"
    return f"{spec.name}({', '.join(f'{k}={v}' for k, v in spec.params)})"


def _split(ref: str) -> tuple[str, str]:
    where, sep, name = ref.rpartition(":")
    return where, name if sep else ""


def frozen_value(value: Any) -> Any:
    """A TOML value made immutable (lists as tuples, tables as read-only mappings)."""
    if isinstance(value, list):
        return tuple(frozen_value(v) for v in value)
    if isinstance(value, dict):
        return types.MappingProxyType({k: frozen_value(v) for k, v in value.items()})
    return value


def thawed_value(value: Any) -> Any:
    """A frozen value back as plain JSON data (tuples as lists, mappings as dicts)."""
    if isinstance(value, tuple):
        return [thawed_value(v) for v in value]
    if isinstance(value, Mapping):
        return {k: thawed_value(v) for k, v in value.items()}
    return value


_LOADED: dict[tuple[str, str], types.ModuleType] = {}  # (file, source hash): one module each


def _module_from_source(file: Path, source: str) -> types.ModuleType:
    """The controller file's module, executed from `source` (the text that travels with the
    run, so a process on another host runs the very same code); once per text."""
    digest = hashlib.sha256(source.encode()).hexdigest()[:16]
    cached = _LOADED.get((str(file), digest))
    if cached is not None:
        return cached
    name = f"testudo_user_controller_{file.stem.replace('-', '_')}_{digest}"
    module = types.ModuleType(name)
    module.__file__ = str(file)
    sys.modules[name] = module  # dataclasses and typing look the module up by name
    try:
        exec(compile(source, str(file), "exec"), module.__dict__)
    except BaseException:
        del sys.modules[name]
        raise
    _LOADED[(str(file), digest)] = module
    return module


def load_controller(
    path: str,
    ref: str,
    params: Mapping[str, Any] | None,
    *,
    source: str | None = None,
) -> ControllerSpec:
    """Check and import the controller `ref` of the scenario at `path`.

    A "file.py:Class" reference is resolved against the scenario file's folder; `source`, when
    given (a scenario fetched from the run), is used instead of reading that file.
    """
    cls, source, source_name = load_class(path, KEY, ref, source=source)
    cls_name = cls.__name__
    if not callable(getattr(cls, "control", None)):
        raise ScenarioError(f"{path}: {KEY}: {cls_name} has no control(obs) method")
    if inspect.isabstract(cls):
        missing = ", ".join(sorted(cls.__abstractmethods__))
        raise ScenarioError(f"{path}: {KEY}: {cls_name} leaves abstract: {missing}")
    kwargs = dict(params or {})
    check_signature(path, cls, kwargs)
    frozen = tuple((k, frozen_value(v)) for k, v in kwargs.items())
    return ControllerSpec(ref, cls, frozen, source, source_name)


def load_class(
    path: str, key: str, ref: str, *, source: str | None = None
) -> tuple[type, str, str]:
    """The class a plug-in reference names, with its file's source text and file name.

    Args:
        path: the scenario file (a relative "file.py:Class" is resolved against its folder).
        key: the scenario key, for the one-line ScenarioError.
        ref: "file.py:Class" or "pkg.mod:Class".
        source: the file's text when it came with the run (the file need not exist here).
    """
    where, cls_name = _split(ref)
    if not where or not cls_name or not cls_name.isidentifier():
        raise ScenarioError(
            f"{path}: {key}: expected 'file.py:Class' or 'package.module:Class', got {ref!r}"
        )
    if where.endswith(".py"):
        file = Path(where)
        if not file.is_absolute():
            file = Path(path).parent / file
        if source is None:
            try:
                source = file.read_text(encoding="utf-8")
            except FileNotFoundError:
                raise ScenarioError(f"{path}: {key}: no such file {file}") from None
            except (OSError, UnicodeDecodeError) as exc:
                raise ScenarioError(f"{path}: {key}: cannot read {file}: {exc}") from None
        try:
            module = _module_from_source(file, source)
        except Exception as exc:
            raise ScenarioError(f"{path}: {key}: {file} fails to load: {one_line(exc)}") from None
        source_name = file.name
    else:
        try:
            module = importlib.import_module(where)
        except Exception as exc:
            raise ScenarioError(
                f"{path}: {key}: cannot import module {where!r}: {one_line(exc)}"
            ) from None
        source, source_name = _module_source(module)
    cls = getattr(module, cls_name, None)
    if not isinstance(cls, type):
        raise ScenarioError(f"{path}: {key}: {where} has no class {cls_name}")
    return cls, source, source_name


def _module_source(module: types.ModuleType) -> tuple[str, str]:
    try:
        file = inspect.getsourcefile(module)
        if file is None:
            return "", ""
        return Path(file).read_text(encoding="utf-8"), Path(file).name
    except (OSError, TypeError):
        return "", ""


def check_signature(
    path: str,
    cls: type,
    kwargs: dict[str, Any],
    *,
    key: str = KEY,
    params_key: str = PARAMS_KEY,
    context: str = "ControllerContext",
) -> None:
    """cls(ctx, **kwargs) must bind: ctx positional first, the params by keyword; a problem
    is one ScenarioError line naming `path` and the key (`key`, or `params_key`.name)."""
    try:
        sig = inspect.signature(cls)
    except (TypeError, ValueError):
        return  # a signature Python cannot show (a C class): the first call will tell
    ps = list(sig.parameters.values())
    positional = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    if not ps or ps[0].kind not in (*positional, inspect.Parameter.VAR_POSITIONAL):
        raise ScenarioError(
            f"{path}: {key}: {cls.__qualname__}(ctx, ...) must take the {context} as "
            "its first positional argument"
        )
    rest = ps[1:] if ps[0].kind != inspect.Parameter.VAR_POSITIONAL else ps
    named = {p.name: p for p in rest if p.kind != inspect.Parameter.VAR_POSITIONAL}
    var_kw = any(p.kind == inspect.Parameter.VAR_KEYWORD for p in rest)
    for key in kwargs:
        p = named.get(key)
        if (p is None and not var_kw) or (p is not None and p.kind in
                                          (inspect.Parameter.POSITIONAL_ONLY,
                                           inspect.Parameter.VAR_KEYWORD)):  # fmt: skip
            raise ScenarioError(
                f"{path}: {params_key}.{key}: {cls.__qualname__}() has no parameter {key!r}"
            )
    for p in rest:
        if (
            p.default is inspect.Parameter.empty
            and p.kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
            and p.name not in kwargs
        ):
            raise ScenarioError(
                f"{path}: {params_key}: {cls.__qualname__}() needs {p.name!r} (no default)"
            )
    for key, value in kwargs.items():
        p = named.get(key)
        want = None if p is None else p.annotation
        if isinstance(want, str):  # `from __future__ import annotations`: plain names only
            want = {"float": float, "int": int, "bool": bool, "str": str}.get(want)
        if want in (float, int, bool, str) and not _fits(value, want):
            raise ScenarioError(
                f"{path}: {params_key}.{key}: {cls.__qualname__}() wants {want.__name__}, "
                f"got {value!r}"
            )


def _fits(value: Any, want: type) -> bool:
    if want is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if want is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, want)


def one_line(exc: BaseException) -> str:
    """An exception as one line: its type and its message, whitespace collapsed."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# ---------------------------------------------------------------------------------------------
# Running: every driver calls these (through testudo.agents.core), so every driver fails alike.


def build_controller(spec_cls: type, kwargs: Mapping[str, Any], ctx: ControllerContext) -> Any:
    """cls(ctx, **params); a failure is one ControllerError line naming class and agent."""
    try:
        return spec_cls(ctx, **kwargs)
    except ScenarioError:  # a controller file that failed to load here (_Unloadable)
        raise
    except Exception as exc:
        raise ControllerError(
            f"{spec_cls.__qualname__}: agent {ctx.agent}: __init__ raised {one_line(exc)}"
        ) from None


def checked_control(controller: Any, obs: Observation, agent: int, m: int) -> np.ndarray:
    """controller.control(obs) as a float array of shape (m,), or one ControllerError line.

    A non-finite u from finite observations is the controller's fault; once the loop itself
    has overflowed (a diverging run in absolute coordinates), non-finite values pass through,
    as the paper's (9) would compute them.
    """
    name = type(controller).__qualname__
    try:
        u = np.array(controller.control(obs), dtype=float)  # a copy: the history keeps it
    except Exception as exc:
        raise ControllerError(
            f"{name}: agent {agent}, step {obs.step}: control() raised {one_line(exc)}"
        ) from None
    if u.shape != (m,):
        raise ControllerError(
            f"{name}: agent {agent}, step {obs.step}: control() returned shape {u.shape}, "
            f"expected ({m},)"
        )
    # math.isfinite over the list: a fifth of the cost of np.isfinite(u).all() for small m
    if not all(map(math.isfinite, u.tolist())) and _finite(obs):
        raise ControllerError(
            f"{name}: agent {agent}, step {obs.step}: control() returned a non-finite value "
            f"{u.tolist()} from finite observations"
        )
    return u


def _finite(obs: Observation) -> bool:
    return bool(np.isfinite(obs.x_hat).all()) and all(
        nb.x_hat is None or bool(np.isfinite(nb.x_hat).all()) for nb in obs.neighbours
    )
