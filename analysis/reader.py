"""Reading run.mcap back into numpy arrays indexed [step, agent, component].

One sequential pass over the file (testudo.analysis.mcap_scan) collects the metadata and every
message at once. It needs no summary section, so a file cut short by a crash (kill -9 of the
recorder) is read up to its last complete chunk; the run is then trimmed to the steps for
which every agent's state and the proxy's record are present, and a warning says how much was
salvaged. Channels follow the MCAP contract of topics are parsed with
:func:`testudo.logformat.names.parse`, never built here, and every message is decoded and
validated as its type (testudo.logformat.names.message_type); null numbers read back as NaN.

This is testudo's one reader of run files: analysis, the launcher's summary and the bench
all read through :func:`read_run`. Several files of one run (segments run.mcap, run.001.mcap,
... written when the recorder rolls over (`--segment-mib`) or is restarted, or the run's
folder holding them) are read together, in segment order (testudo.logformat.mcap_log.segment_files);
every message carries its step, so a step split across two segments is whole again.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from testudo.analysis.mcap_scan import McapScan
from testudo.logformat import names
from testudo.logformat.mcap_log import segment_files
from testudo.model.errors import RunFileError, ScenarioError
from testudo.model.messages import vector
from testudo.model.scenario import Scenario, parse_scenario


@dataclasses.dataclass(frozen=True, eq=False)
class RunData:
    """One recorded run, trimmed to its `steps` complete steps.

    State arrays are [step, agent, component]; `attacked[k, i]` is the proxy's alpha_i(k);
    `fate[k, e]` is the fate of the packet of step k on `scenario.edges[e]`: 1 delivered (at
    step k + delay[k, e]), 0 dropped (`drops` has by which models), 2 still in flight when the
    run ended (delay models), -1 no record of it; `in_flight[k]` the packets on their way
    after step k (so that sent = dropped + delivered + in flight over steps 0..k);
    `packet_x_hat` / `packet_u_prev`
    are what each sender put on the wire (NaN where not recorded); `step_log_ns[k]` is when
    the recorder received the proxy's record of step k (its log time, ns).
    """

    paths: tuple[str, ...]
    run_id: str
    scenario: Scenario
    run_info: dict[str, object]
    steps: int
    x: np.ndarray
    z: np.ndarray
    x_hat: np.ndarray
    u: np.ndarray
    attacked: np.ndarray
    sent: np.ndarray
    dropped: np.ndarray
    delivered: np.ndarray
    fate: np.ndarray
    delay: np.ndarray
    drops: tuple[tuple[int, int, int, tuple[str, ...]], ...]  # (step sent, edge, step, by)
    in_flight: np.ndarray
    model_hits: dict[str, list[tuple[int, tuple[int, ...]]]]  # model -> (step, unit) attacked
    packet_x_hat: np.ndarray
    packet_u_prev: np.ndarray
    packets_sent: np.ndarray
    step_log_ns: np.ndarray
    messages: int
    complete: bool
    warnings: tuple[str, ...]
    other: dict[str, list[Any]]
    # (receiver, sender, packet step, attacks, replay source step or None) per changed packet
    deceived: tuple[tuple[int, int, int, tuple[str, ...], int | None], ...] = ()
    # (receiver, sender, packet step, age, statistic or None, accepted) per detector verdict
    verdicts: tuple[tuple[int, int, int, int, float | None, bool], ...] = ()

    @property
    def t(self) -> np.ndarray:
        """Time of each step in seconds (k * dt)."""
        return np.arange(self.steps) * self.scenario.run.dt

    def to_pandas(self) -> Any:
        """One row per step and agent: step, t, agent, attacked, x0.., z0.., x_hat0.., u0..
        (the columns of `analyze --export`'s states.csv, numbered by component)."""
        steps, agents = self.x.shape[:2]
        cols: dict[str, np.ndarray] = {
            "step": np.repeat(np.arange(steps), agents),
            "t": np.repeat(self.t, agents),
            "agent": np.tile(np.arange(agents), steps),
            "attacked": self.attacked[:steps].reshape(-1).astype(int),
        }
        for prefix, arr in (("x", self.x), ("z", self.z), ("x_hat", self.x_hat), ("u", self.u)):
            flat = arr.reshape(steps * agents, -1)
            cols.update({f"{prefix}{c}": flat[:, c] for c in range(flat.shape[1])})
        return pandas_module().DataFrame(cols)


def pandas_module() -> Any:
    """pandas, an optional extra: imported only when a frame is asked for."""
    try:
        return importlib.import_module("pandas")
    except ModuleNotFoundError:
        raise ModuleNotFoundError(
            "to_pandas() needs pandas, an optional extra: pip install 'testudo[pandas]'"
        ) from None


def run_files(paths: list[Path] | tuple[Path, ...]) -> list[Path]:
    """The files of one run: directories are expanded to their *.mcap segments, in order."""
    files: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = segment_files(p)
            if not found:
                raise RunFileError(f"{p}: no .mcap files in this directory")
            files.extend(found)
        elif p.exists():
            files.append(p)
        else:
            raise RunFileError(f"{p}: no such file")
    if not files:
        raise RunFileError("no run file given")
    return files


class _Raw:
    """Decoded messages of one or more files, before they become arrays."""

    def __init__(self) -> None:
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.run_ids: set[str] = set()
        self.by_kind: dict[tuple, list[Any]] = defaultdict(list)
        self.step_log_ns: dict[int, int] = {}  # proxy/step: step -> log time
        self.messages = 0
        self.cut: list[str] = []


def _read_file(path: Path, raw: _Raw) -> None:
    """Every testudo message of `path`, decoded as its type (testudo.analysis.mcap_scan)."""
    scan = McapScan(path)
    kinds: dict[int, tuple[tuple, msgspec.json.Decoder] | None] = {}
    count = 0
    for rec in scan.records():
        if rec[0] == "message":
            found = kinds.get(rec[1])
            if found is None:
                continue
            kind, dec = found
            try:
                msg = dec.decode(rec[3])
            except msgspec.DecodeError as exc:
                raw.cut.append(f"{path}: unreadable message after {count} messages ({exc})")
                break
            raw.by_kind[kind].append(msg)
            if kind == ("step",):
                raw.step_log_ns[msg.step] = rec[2]
            count += 1
        elif rec[0] == "channel":
            kind = _kind(rec[2], raw)
            kinds[rec[1]] = None if kind is None else (kind, _decoder(rec[2]))
        elif rec[0] == "attachment":
            raw.attachments.setdefault(rec[1], rec[3])
        else:
            raw.metadata.setdefault(rec[1], rec[2])
    if scan.problem is not None:
        raw.cut.append(scan.problem)
    raw.messages += count


_DECODERS: dict[Any, msgspec.json.Decoder] = {}


def _decoder(topic: str) -> msgspec.json.Decoder:
    """The validating decoder of a topic's message type (untyped for a key of no stream)."""
    kind = names.message_type(topic)
    if kind not in _DECODERS:
        _DECODERS[kind] = msgspec.json.Decoder(kind if kind is not None else Any)
    return _DECODERS[kind]


def _kind(topic: str, raw: _Raw) -> tuple | None:
    """("state", i), ("packet", i), ("inbox", i), ("step",) or ("other", topic); None: foreign."""
    try:
        run_id, parts = names.parse(topic)
    except ValueError:
        return None
    raw.run_ids.add(run_id)
    if len(parts) == 3 and parts[0] == "agent" and parts[2] in ("state", "packet", "inbox"):
        try:
            return (parts[2], int(parts[1]))
        except ValueError:
            return None
    if topic == names.proxy_step(run_id):
        return ("step",)
    return ("other", "/".join(parts))


def read_run(paths: list[Path] | tuple[Path, ...] | Path | str) -> RunData:
    """Read one run from a file, several segment files or a directory; RunFileError if unusable."""
    if isinstance(paths, str | Path):
        paths = [Path(paths)]
    files = run_files(paths)
    raw = _Raw()
    for f in files:
        _read_file(f, raw)
    label = files[0] if len(files) == 1 else f"{files[0]} (+{len(files) - 1} more)"
    if not raw.run_ids:
        raise RunFileError(f"{label}: no testudo channels (an MCAP file from another tool?)")
    if "scenario" not in raw.metadata or "toml" not in raw.metadata["scenario"]:
        raise RunFileError(f"{label}: no scenario metadata: not a testudo run file")
    info = {k: _json_or_text(v) for k, v in raw.metadata.get("run", {}).items()}
    run_id = info.get("run_id")
    if not isinstance(run_id, str):
        if len(raw.run_ids) > 1:
            raise RunFileError(f"{label}: several runs in these files: {sorted(raw.run_ids)}")
        run_id = next(iter(raw.run_ids))
    try:
        scenario = parse_scenario(
            raw.metadata["scenario"]["toml"],
            f"{label} [scenario]",
            controller_source=_controller_source(raw),
        )
    except ScenarioError as exc:
        raise RunFileError(f"recorded scenario is unusable: {exc}") from None
    return _assemble(files, run_id, scenario, info, raw)


def _controller_source(raw: _Raw) -> str | None:
    """The recorded source of the run's controller file (testudo/logformat/mcap_log.py): the
    record is read without the folder it was run from."""
    name = raw.metadata.get("controller", {}).get("source", "")
    data = raw.attachments.get(name) if name else None
    return None if data is None else data.decode()


def _json_or_text(v: str) -> object:
    try:
        return json.loads(v)
    except ValueError:
        return v


def _assemble(files, run_id: str, sc: Scenario, info: dict, raw: _Raw) -> RunData:
    A, n, m = len(sc.agents), sc.dynamics.n, sc.dynamics.m
    states = [raw.by_kind.get(("state", i), []) for i in range(A)]
    steps_msgs = raw.by_kind.get(("step",), [])
    if not any(states):
        raise RunFileError(f"{files[0]}: no agent state channels for run {run_id!r}")
    top = max([o.step for s in states for o in s] + [o.step for o in steps_msgs]) + 1
    have = np.zeros((top, A + 1), dtype=bool)  # column A: proxy/step
    x = np.full((top, A, n), np.nan)
    z, x_hat = np.full_like(x, np.nan), np.full_like(x, np.nan)
    u = np.full((top, A, m), np.nan)
    verdicts = []
    for i, objs in enumerate(states):
        if not objs:
            continue
        verdicts.extend((i, v.sender, v.step, v.age, v.statistic, v.accepted)
                        for o in objs for v in o.verdicts)  # fmt: skip
        k = np.fromiter((o.step for o in objs), int, len(objs))
        have[k, i] = True
        x[k, i] = vector([o.x for o in objs])
        z[k, i] = vector([o.z for o in objs])
        x_hat[k, i] = vector([o.x_hat for o in objs])
        u[k, i] = vector([o.u for o in objs])
    attacked = np.zeros((top, A), dtype=bool)
    counts = np.zeros((top, 4), dtype=int)
    hits: dict[str, list[tuple[int, tuple[int, ...]]]] = {}
    for o in steps_msgs:
        k = o.step
        have[k, A] = True
        attacked[k, o.attacked] = True
        counts[k] = (o.sent, o.dropped, o.delivered, o.in_flight)
        for name, units in o.hits.items():
            hits.setdefault(name, []).extend((k, tuple(u)) for u in units)
    missing = np.flatnonzero(~have.all(axis=1))
    T = int(missing[0]) if missing.size else top
    warnings = list(raw.cut)
    expected = info.get("steps")
    if top > T or raw.cut:
        warnings.append(
            f"salvaged {T} complete steps (0..{T - 1}) from {raw.messages} messages"
            + (f" of a {expected}-step run" if isinstance(expected, int) else "")
        )
    elif isinstance(expected, int) and expected > T:
        warnings.append(f"the run stopped after {T} of {expected} steps")
    if T == 0:
        raise RunFileError(f"{files[0]}: no complete step recorded (salvage found nothing usable)")
    edge_index = {(e.sender, e.receiver): j for j, e in enumerate(sc.edges)}
    fate = np.full((T, len(sc.edges)), -1, dtype=np.int8)
    delay = np.full((T, len(sc.edges)), -1, dtype=np.int16)
    drops = []
    deceived = []
    for r in range(1, A):
        for o in raw.by_kind.get(("inbox", r), []):
            k = o.step
            if k >= T:
                continue
            deceived.extend((r, d.sender, d.step, tuple(d.attacks), d.source) for d in o.deceived)
            for d in o.delayed:  # in flight until an inbox says otherwise
                fate[k, edge_index[(d.sender, r)]] = 2
            for p in o.packets:
                e = edge_index[(p.sender, r)]
                fate[p.step, e], delay[p.step, e] = 1, k - p.step
            if o.drops:
                for d in o.drops:
                    e = edge_index[(d.sender, r)]
                    fate[d.step, e] = 0
                    drops.append((d.step, e, k, tuple(d.by)))
            else:  # a record of before the fault models: the dropped packets are of step k
                for s in o.dropped:
                    fate[k, edge_index[(s, r)]] = 0
                    drops.append((k, edge_index[(s, r)], k, ()))
    pk_x = np.full((T, A, n), np.nan)
    pk_u = np.full((T, A, m), np.nan)
    sent_by = np.zeros(A, dtype=int)
    for i in range(A):
        objs = [o for o in raw.by_kind.get(("packet", i), []) if o.step < T]
        sent_by[i] = len(objs)
        if objs:
            k = np.fromiter((o.step for o in objs), int, len(objs))
            pk_x[k, i] = vector([o.x_hat for o in objs])
            pk_u[k, i] = vector([o.u_prev for o in objs])
    other = {k[1]: v for k, v in raw.by_kind.items() if k[0] == "other"}
    log_ns = np.zeros(T, dtype=np.int64)
    for k, t in raw.step_log_ns.items():
        if k < T:
            log_ns[k] = t
    return RunData(
        paths=tuple(str(f) for f in files),
        run_id=run_id,
        scenario=sc,
        run_info=info,
        steps=T,
        x=x[:T],
        z=z[:T],
        x_hat=x_hat[:T],
        u=u[:T],
        attacked=attacked[:T],
        sent=counts[:T, 0],
        dropped=counts[:T, 1],
        delivered=counts[:T, 2],
        fate=fate,
        delay=delay,
        drops=tuple(sorted(drops)),
        in_flight=counts[:T, 3],
        model_hits={n: sorted(h for h in v if h[0] < T) for n, v in hits.items()},
        packet_x_hat=pk_x,
        packet_u_prev=pk_u,
        packets_sent=sent_by,
        step_log_ns=log_ns,
        messages=raw.messages,
        complete=not raw.cut,
        warnings=tuple(warnings),
        other=other,
        deceived=tuple(sorted(deceived)),
        verdicts=tuple(sorted(v for v in verdicts if v[2] < T)),
    )
