"""Reading run.mcap back into numpy arrays indexed [step, agent, component].

One sequential pass over the file collects the
metadata and every message at once (the way mcap's NonSeekingReader reads, see `_read_file`).
It needs no summary section, so a file cut short by a crash (kill -9 of the recorder) is read
up to its last complete chunk; the run is then trimmed
to the steps for which every agent's state and the proxy's record are present, and a warning
says how much was salvaged. Channels follow the MCAP contract of issue 3: topics are parsed
with :func:`network.names.parse`, never built here.

Several files of one run (segments run.mcap, run.001.mcap, ... or a directory holding them)
are read together: every message carries its step, so their order does not matter.
"""

from __future__ import annotations

import dataclasses
import json
import re
import struct
from collections import defaultdict
from pathlib import Path

import numpy as np

from network import names
from testudo.errors import UserError
from testudo.scenario import Scenario, ScenarioError, parse_scenario

_SEGMENT = re.compile(r"\.(\d+)\.mcap$")


@dataclasses.dataclass(frozen=True, eq=False)
class RunData:
    """One recorded run, trimmed to its `steps` complete steps.

    State arrays are [step, agent, component]; `attacked[k, i]` is the proxy's alpha_i(k);
    `fate[k, e]` is 1 when the packet on `scenario.edges[e]` was delivered at step k, 0 when
    it was dropped and -1 when the inbox record is missing; `packet_x_hat` / `packet_u_prev`
    are what each sender put on the wire (NaN where not recorded).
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
    packet_x_hat: np.ndarray
    packet_u_prev: np.ndarray
    packets_sent: np.ndarray
    messages: int
    complete: bool
    warnings: tuple[str, ...]
    other: dict[str, list[dict]]

    @property
    def t(self) -> np.ndarray:
        """Time of each step in seconds (k * dt)."""
        return np.arange(self.steps) * self.scenario.run.dt


def run_files(paths: list[Path] | tuple[Path, ...]) -> list[Path]:
    """The files of one run: directories are expanded to their *.mcap segments, in order."""
    files: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = sorted(p.glob("*.mcap"), key=_segment_key)
            if not found:
                raise UserError(f"{p}: no .mcap files in this directory")
            files.extend(found)
        elif p.exists():
            files.append(p)
        else:
            raise UserError(f"{p}: no such file")
    if not files:
        raise UserError("no run file given")
    return files


def _segment_key(p: Path) -> tuple[str, int]:
    m = _SEGMENT.search(p.name)
    return (p.name[: m.start()] if m else p.name[: -len(".mcap")], int(m.group(1)) if m else 0)


class _Raw:
    """Decoded messages of one or more files, before they become arrays."""

    def __init__(self) -> None:
        self.metadata: dict[str, dict[str, str]] = {}
        self.run_ids: set[str] = set()
        self.by_kind: dict[tuple, list[dict]] = defaultdict(list)
        self.messages = 0
        self.cut: list[str] = []


_MAGIC = b"\x89MCAP0\r\n"
_CHANNEL, _MESSAGE, _CHUNK, _METADATA, _DATA_END, _FOOTER = 0x04, 0x05, 0x06, 0x0C, 0x0F, 0x02
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


def _string(buf, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    return bytes(buf[pos + 4 : pos + 4 + n]).decode(), pos + 4 + n


def _string_map(buf, pos: int) -> dict[str, str]:
    (size,) = _U32.unpack_from(buf, pos)
    pos, end, out = pos + 4, pos + 4 + size, {}
    while pos < end:
        k, pos = _string(buf, pos)
        out[k], pos = _string(buf, pos)
    return out


def _decompress(compression: str, data, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(bytes(data))
    raise ValueError(f"unknown chunk compression {compression!r}")


def _read_file(path: Path, raw: _Raw) -> None:
    """One sequential pass over the MCAP records of `path` (the spec's data section).

    A small reader of our own rather than mcap's StreamReader: that one builds a Python
    object per record and takes ~10 s for a 10,000-step run; this takes ~2 s. It reads what
    StreamReader / NonSeekingReader read (tests/test_analysis.py checks the two agree) and
    stops at the first record that runs past the end of a cut-short file.
    """
    data = path.read_bytes()
    if len(data) < len(_MAGIC):
        raise UserError(f"{path}: empty or not an MCAP file ({len(data)} bytes)")
    if data[: len(_MAGIC)] != _MAGIC:
        raise UserError(f"{path}: not an MCAP file")
    kinds: dict[int, tuple | None] = {}
    state = {"count": 0, "kinds": kinds}
    try:
        done = _records(memoryview(data), len(_MAGIC), raw, state, top=True)
    except Exception as exc:  # a corrupt record: keep what came before it
        done = False
        raw.cut.append(f"{path}: unreadable record after {state['count']} messages ({exc})")
    else:
        if not done:
            raw.cut.append(f"{path}: cut short after {state['count']} messages")
    raw.messages += state["count"]


def _records(buf: memoryview, pos: int, raw: _Raw, state: dict, *, top: bool) -> bool:
    """Parse records from `pos`; True when the data section ended properly (DataEnd/Footer)."""
    kinds, by_kind, loads, end = state["kinds"], raw.by_kind, json.loads, len(buf)
    while pos + 9 <= end:
        op = buf[pos]
        (length,) = _U64.unpack_from(buf, pos + 1)
        body, pos = pos + 9, pos + 9 + length
        if pos > end:
            return False  # this record was cut off: everything before it is kept
        if op == _MESSAGE:
            (cid,) = _U16.unpack_from(buf, body)
            kind = kinds.get(cid)
            if kind is not None:
                by_kind[kind].append(loads(bytes(buf[body + 22 : pos])))
                state["count"] += 1
        elif op == _CHUNK:
            (size,) = _U64.unpack_from(buf, body + 16)
            compression, p = _string(buf, body + 28)
            (n,) = _U64.unpack_from(buf, p)
            inner = _decompress(compression, buf[p + 8 : p + 8 + n], size)
            _records(memoryview(inner), 0, raw, state, top=False)
        elif op == _CHANNEL:
            (cid,) = _U16.unpack_from(buf, body)
            topic, _ = _string(buf, body + 4)
            kinds[cid] = _kind(topic, raw)
        elif op == _METADATA:
            name, p = _string(buf, body)
            raw.metadata.setdefault(name, _string_map(buf, p))
        elif top and op in (_DATA_END, _FOOTER):
            return True
    return not top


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
    """Read one run from a file, several segment files or a directory; UserError if unusable."""
    if isinstance(paths, str | Path):
        paths = [Path(paths)]
    files = run_files(paths)
    raw = _Raw()
    for f in files:
        _read_file(f, raw)
    label = files[0] if len(files) == 1 else f"{files[0]} (+{len(files) - 1} more)"
    if not raw.run_ids:
        raise UserError(f"{label}: no testudo channels (an MCAP file from another tool?)")
    if "scenario" not in raw.metadata or "toml" not in raw.metadata["scenario"]:
        raise UserError(f"{label}: no scenario metadata: not a testudo run file")
    info = {k: _json_or_text(v) for k, v in raw.metadata.get("run", {}).items()}
    run_id = info.get("run_id")
    if not isinstance(run_id, str):
        if len(raw.run_ids) > 1:
            raise UserError(f"{label}: several runs in these files: {sorted(raw.run_ids)}")
        run_id = next(iter(raw.run_ids))
    try:
        scenario = parse_scenario(raw.metadata["scenario"]["toml"], f"{label} [scenario]")
    except ScenarioError as exc:
        raise UserError(f"recorded scenario is unusable: {exc}") from None
    return _assemble(files, run_id, scenario, info, raw)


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
        raise UserError(f"{files[0]}: no agent state channels for run {run_id!r}")
    top = max([o["step"] for s in states for o in s] + [o["step"] for o in steps_msgs]) + 1
    have = np.zeros((top, A + 1), dtype=bool)  # column A: proxy/step
    x = np.full((top, A, n), np.nan)
    z, x_hat = np.full_like(x, np.nan), np.full_like(x, np.nan)
    u = np.full((top, A, m), np.nan)
    for i, objs in enumerate(states):
        if not objs:
            continue
        k = np.fromiter((o["step"] for o in objs), int, len(objs))
        have[k, i] = True
        x[k, i] = [o["x"] for o in objs]
        z[k, i] = [o["z"] for o in objs]
        x_hat[k, i] = [o["x_hat"] for o in objs]
        u[k, i] = [o["u"] for o in objs]
    attacked = np.zeros((top, A), dtype=bool)
    counts = np.zeros((top, 3), dtype=int)
    for o in steps_msgs:
        k = o["step"]
        have[k, A] = True
        attacked[k, o["attacked"]] = True
        counts[k] = (o["sent"], o["dropped"], o["delivered"])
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
        raise UserError(f"{files[0]}: no complete step recorded (salvage found nothing usable)")
    edge_index = {(e.sender, e.receiver): j for j, e in enumerate(sc.edges)}
    fate = np.full((T, len(sc.edges)), -1, dtype=np.int8)
    for r in range(1, A):
        for o in raw.by_kind.get(("inbox", r), []):
            k = o["step"]
            if k < T:
                for p in o["packets"]:
                    fate[k, edge_index[(p["sender"], r)]] = 1
                for s in o["dropped"]:
                    fate[k, edge_index[(s, r)]] = 0
    pk_x = np.full((T, A, n), np.nan)
    pk_u = np.full((T, A, m), np.nan)
    sent_by = np.zeros(A, dtype=int)
    for i in range(A):
        objs = [o for o in raw.by_kind.get(("packet", i), []) if o["step"] < T]
        sent_by[i] = len(objs)
        if objs:
            k = np.fromiter((o["step"] for o in objs), int, len(objs))
            pk_x[k, i] = [o["x_hat"] for o in objs]
            pk_u[k, i] = [o["u_prev"] for o in objs]
    other = {k[1]: v for k, v in raw.by_kind.items() if k[0] == "other"}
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
        packet_x_hat=pk_x,
        packet_u_prev=pk_u,
        packets_sent=sent_by,
        messages=raw.messages,
        complete=not raw.cut,
        warnings=tuple(warnings),
        other=other,
    )
