"""A real-time record's fates and agent steps as columns: one numpy array per field.

A real-time run records one PacketFate per packet and one AgentStep per agent step
(testudo.model.messages). Kept as Python objects, a long run's analysis would grow by an
object per message; :class:`FateTable` and :class:`StepTable` hold the same fields as
read-only numpy columns instead, in record order. An optional number that is None is
:data:`NONE`; a string field (fate, clock) is its index in :data:`FATES` / :data:`CLOCKS`.
The reader (testudo.analysis.reader) fills them a chunk at a time with :class:`TableBuilder`,
which writes a block of messages at a time into columns grown by doubling. `table.row(i)`
and iteration give the messages back, one at a time, to code that wants one (the fates
replay hands a step's to its recorder).

:class:`PairIndex` finds the last row of a pair such as (step, agent) among many rows without
a dict entry per row: the timing checks (testudo.agents.timing) and the hops
(testudo.analysis.hops) look agent steps up with it.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Iterable, Iterator
from typing import Any, ClassVar

import msgspec
import numpy as np

from testudo.model.messages import AgentStep, ClockName, Fate, PacketFate

NONE = np.iinfo(np.int64).min  # an optional number that is None
FATES: tuple[str, ...] = typing.get_args(Fate)  # "on_time", "late", "dropped", "held"
CLOCKS: tuple[str, ...] = typing.get_args(ClockName)
ITER_BLOCK = 4096  # rows turned back into messages at a time


@dataclasses.dataclass(frozen=True)
class Column:
    """One field of a message as a column: "int", "opt" (None as NONE), "bool" or "code"
    (the index of its string in `codes`)."""

    name: str
    kind: str
    codes: tuple[str, ...] = ()

    @property
    def dtype(self) -> type:
        """The column's numpy dtype."""
        return {"bool": np.bool_, "code": np.int8}.get(self.kind, np.int64)

    def encode(self, values: tuple) -> np.ndarray:
        """A tuple of the field's values as the column's array."""
        if self.kind == "opt":
            values = tuple(NONE if v is None else v for v in values)
        elif self.kind == "code":
            index = {c: i for i, c in enumerate(self.codes)}
            values = tuple(index[v] for v in values)
        return np.array(values, dtype=self.dtype)

    def decode(self, values: list) -> list:
        """The column's values (a list) as the message field's."""
        if self.kind == "opt":
            return [None if v == NONE else v for v in values]
        if self.kind == "code":
            return [self.codes[v] for v in values]
        return values


class _Table:
    """What both tables share: length, rows back as messages, selection, concatenation."""

    COLUMNS: ClassVar[tuple[Column, ...]]
    MESSAGE: ClassVar[type]

    def __len__(self) -> int:
        return len(self.step)

    def columns(self) -> dict[str, np.ndarray]:
        """{field: column}, in the message's field order."""
        return {c.name: getattr(self, c.name) for c in self.COLUMNS}

    def row(self, i: int) -> Any:
        """Row i as its message (PacketFate or AgentStep)."""
        return self.MESSAGE(*(c.decode([getattr(self, c.name)[i].item()])[0]
                              for c in self.COLUMNS))  # fmt: skip

    def __iter__(self) -> Iterator[Any]:
        """The rows as messages, in record order, made a block at a time."""
        for lo in range(0, len(self), ITER_BLOCK):
            cols = [c.decode(getattr(self, c.name)[lo : lo + ITER_BLOCK].tolist())
                    for c in self.COLUMNS]  # fmt: skip
            for values in zip(*cols, strict=True):
                yield self.MESSAGE(*values)

    def take(self, rows: np.ndarray) -> Any:
        """The table of `rows` (a boolean mask or row numbers), in that order."""
        return type(self)(**{k: _frozen(v[rows]) for k, v in self.columns().items()})

    def strings(self, name: str) -> np.ndarray:
        """A code column (fate, clock) as an object array of its strings."""
        col = next(c for c in self.COLUMNS if c.name == name)
        return np.array(col.codes, dtype=object)[getattr(self, name)]

    @classmethod
    def of(cls, messages: Iterable[Any]) -> Any:
        """The table of messages (or a table of this kind, as it is)."""
        if isinstance(messages, cls):
            return messages
        b = TableBuilder(cls)
        b.extend(list(messages))
        return b.table()

    @classmethod
    def empty(cls) -> Any:
        """A table of no rows."""
        return cls(**{c.name: _frozen(np.zeros(0, dtype=c.dtype)) for c in cls.COLUMNS})

    @classmethod
    def concat(cls, tables: list) -> Any:
        """The rows of `tables`, one after the other."""
        if not tables:
            return cls.empty()
        if len(tables) == 1:
            return tables[0]
        return cls(**{c.name: _frozen(np.concatenate([getattr(t, c.name) for t in tables]))
                      for c in cls.COLUMNS})  # fmt: skip


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class FateTable(_Table):
    """Packet fates as columns (the fields of testudo.model.messages.PacketFate)."""

    step: np.ndarray
    sender: np.ndarray
    receiver: np.ndarray
    fate: np.ndarray  # index into FATES
    sent_ns: np.ndarray
    deadline_ns: np.ndarray
    clock: np.ndarray  # index into CLOCKS
    arrival_ns: np.ndarray  # NONE: never arrived
    used: np.ndarray  # NONE: never used
    proxy_in_ns: np.ndarray
    proxy_out_ns: np.ndarray
    hold_ns: np.ndarray

    COLUMNS: ClassVar[tuple[Column, ...]] = (
        Column("step", "int"), Column("sender", "int"), Column("receiver", "int"),
        Column("fate", "code", FATES), Column("sent_ns", "int"), Column("deadline_ns", "int"),
        Column("clock", "code", CLOCKS), Column("arrival_ns", "opt"), Column("used", "opt"),
        Column("proxy_in_ns", "opt"), Column("proxy_out_ns", "opt"), Column("hold_ns", "opt"),
    )  # fmt: skip
    MESSAGE: ClassVar[type] = PacketFate

    def code(self, fate: str) -> int:
        """The code of a fate string in the `fate` column."""
        return FATES.index(fate)


@dataclasses.dataclass(frozen=True, eq=False)
class StepTable(_Table):
    """Agent steps as columns (the fields of testudo.model.messages.AgentStep)."""

    step: np.ndarray
    agent: np.ndarray
    tick_ns: np.ndarray
    clock: np.ndarray  # index into CLOCKS
    begin_ns: np.ndarray  # NONE: missed
    end_ns: np.ndarray
    missed: np.ndarray
    overrun: np.ndarray
    cpu_ns: np.ndarray  # NONE: not measured

    COLUMNS: ClassVar[tuple[Column, ...]] = (
        Column("step", "int"), Column("agent", "int"), Column("tick_ns", "int"),
        Column("clock", "code", CLOCKS), Column("begin_ns", "opt"), Column("end_ns", "opt"),
        Column("missed", "bool"), Column("overrun", "bool"), Column("cpu_ns", "opt"),
    )  # fmt: skip
    MESSAGE: ClassVar[type] = AgentStep


class TableBuilder:
    """A table filled a list of messages at a time: they wait in a block of at most BLOCK
    and go into the columns together, which grow by doubling.

    Args:
        kind: FateTable or StepTable.
        capacity: the rows to allocate first.
    """

    BLOCK = 1024  # messages kept before they go into the columns

    def __init__(self, kind: type[_Table], capacity: int = 256) -> None:
        self.kind, self.n = kind, 0
        self._cols = {c.name: np.empty(max(1, capacity), dtype=c.dtype) for c in kind.COLUMNS}
        self._block: list = []

    def extend(self, messages: list) -> None:
        """Append messages of the table's kind (their fields go into the columns a block at a
        time; the list can be dropped after)."""
        self._block.extend(messages)
        if len(self._block) >= self.BLOCK:
            self._flush()

    def _flush(self) -> None:
        messages, self._block = self._block, []
        if not messages:
            return
        top = self.n + len(messages)
        cap = len(self._cols["step"])
        if top > cap:
            while cap < top:
                cap *= 2
            for name, old in self._cols.items():
                new = np.empty(cap, dtype=old.dtype)
                new[: self.n] = old[: self.n]
                self._cols[name] = new
        fields = zip(*(msgspec.structs.astuple(m) for m in messages), strict=True)
        for c, values in zip(self.kind.COLUMNS, fields, strict=True):
            self._cols[c.name][self.n : top] = c.encode(values)
        self.n = top

    def table(self) -> Any:
        """The rows so far as a read-only table (a copy, sized to them)."""
        self._flush()
        return self.kind(**{k: _frozen(v[: self.n].copy()) for k, v in self._cols.items()})


class PairIndex:
    """The last of the rows given for each pair (a, b), found again for any pairs.

    Args:
        a, b: the pairs' two integer columns (a step and an agent, say).
        rows: each pair's row number (default: its position).
    """

    def __init__(self, a: np.ndarray, b: np.ndarray, rows: np.ndarray | None = None) -> None:
        a, b = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
        rows = np.arange(len(a)) if rows is None else np.asarray(rows)
        self.lo = int(b.min()) if len(b) else 0
        self.span = int(b.max()) - self.lo + 1 if len(b) else 1
        keys = a[::-1] * self.span + (b[::-1] - self.lo)
        self.keys, last = np.unique(keys, return_index=True)  # first of the reversed: last
        self.rows = rows[::-1][last]

    def find(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The row of each pair (a[j], b[j]), -1 where there is none."""
        a, b = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
        ok = (b >= self.lo) & (b < self.lo + self.span) & (a != NONE)
        keys = np.where(ok, a, 0) * self.span + (np.where(ok, b, self.lo) - self.lo)
        if not len(self.keys):
            return np.full(len(keys), -1)
        pos = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        return np.where(ok & (self.keys[pos] == keys), self.rows[pos], -1)


def repeats(*columns: np.ndarray) -> np.ndarray:
    """Whether each row's key (its values in `columns`) came in an earlier row."""
    if not len(columns[0]):
        return np.zeros(0, dtype=bool)
    _, first = np.unique(np.stack(columns, axis=1), axis=0, return_index=True)
    out = np.ones(len(columns[0]), dtype=bool)
    out[first] = False
    return out


def edge_of(pairs: dict[tuple[int, int], int], sender: np.ndarray,
            receiver: np.ndarray) -> np.ndarray:  # fmt: skip
    """Each row's edge (`pairs`: (sender, receiver) -> edge); KeyError for an unknown pair."""
    out = np.full(len(sender), -1, dtype=np.int64)
    for (s, r), e in pairs.items():
        out[(sender == s) & (receiver == r)] = e
    bad = np.flatnonzero(out < 0)
    if bad.size:
        raise KeyError((int(sender[bad[0]]), int(receiver[bad[0]])))
    return out
