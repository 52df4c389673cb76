"""A real-time record's fates and agent steps as columns (testudo.agents.fate_table): the
tables give their messages back, a record's analysis holds no PacketFate or AgentStep, and
every computation on the columns equals the object-based one it replaced
(tests/legacy_timing.py), on virtual records and on a process-like one with hop stamps, CPU
times and broken records."""

from __future__ import annotations

import gc
import json

import msgspec
import numpy as np
import pytest
from legacy_reader import legacy_fate_messages
from legacy_timing import LegacyRecordedTiming, legacy_fate_problems, legacy_timing_report
from mcap.reader import make_reader

from testudo.agents.fate_table import FateTable, PairIndex, StepTable, TableBuilder, repeats
from testudo.agents.timing_record import RecordedTiming, fate_problems
from testudo.analysis.reader import read_run
from testudo.analysis.timing import timing_report
from testudo.dashboard.replay import timing_tally
from testudo.dashboard.timing import TimingTally
from testudo.frontend.run_summary import counts_from_record
from testudo.logformat import names
from testudo.logformat.mcap_log import McapLog
from testudo.model.errors import RunFileError
from testudo.model.messages import AgentStep, PacketFate
from testudo.model.scenario import load_scenario, parse_scenario
from testudo.network.simulated import record_realtime

MESSAGES_SEED = 11  # the random messages of the round trip
STAMPS_SEED = 5  # the hop stamps and CPU times given to a virtual record

ATTACKS = (
    '[[attack.latency]]\ntargets = [2, 4]\ndistribution = "lognormal"\nmean_ms = 6\n'
    '[[attack.latency]]\nsenders = [1]\ndistribution = "uniform"\nmax_ms = 25\n'
    "[[attack.stall]]\nagent = 3\nstep = 30\nms = 120\n"
)


def _wedge(late: str, steps: int = 80):
    """formation-wedge in real time at 20 ms with latency and a stall (late as given)."""
    text = load_scenario("formation-wedge").text.replace(
        "[run]\n", f'[run]\nmode = "realtime"\nlate = "{late}"\n', 1
    )
    text = text.replace("dt = 0.1", "dt = 0.02") + "\n" + ATTACKS
    return parse_scenario(text, "wedge-rt.toml").with_overrides(steps=steps)


def _optional(rng, value):
    return None if rng.random() < 0.3 else value


def _messages(rng, n: int) -> tuple[list[PacketFate], list[AgentStep]]:
    fates = [PacketFate(int(rng.integers(-2, 50)), int(rng.integers(0, 6)),
                        int(rng.integers(0, 6)), str(rng.choice(["on_time", "late", "dropped",
                                                                 "held"])),
                        int(rng.integers(0, 2**40)), int(rng.integers(0, 2**40)),
                        str(rng.choice(["virtual", "monotonic"])),
                        *(_optional(rng, int(rng.integers(-(2**40), 2**40))) for _ in range(5)))
             for _ in range(n)]  # fmt: skip
    steps = [AgentStep(int(rng.integers(0, 50)), int(rng.integers(0, 6)),
                       int(rng.integers(0, 2**40)), str(rng.choice(["virtual", "monotonic"])),
                       _optional(rng, int(rng.integers(0, 2**40))),
                       _optional(rng, int(rng.integers(0, 2**40))), bool(rng.random() < 0.2),
                       bool(rng.random() < 0.3), _optional(rng, int(rng.integers(0, 2**30))))
             for _ in range(n)]  # fmt: skip
    return fates, steps


def test_tables_give_back_their_messages_across_growth():
    rng = np.random.default_rng(MESSAGES_SEED)
    fates, steps = _messages(rng, 5000)  # more than ITER_BLOCK, several doublings
    for kind, msgs in ((FateTable, fates), (StepTable, steps)):
        b = TableBuilder(kind, capacity=3)
        for lo in range(0, len(msgs), 777):
            b.extend(msgs[lo : lo + 777])
        table = b.table()
        assert list(table) == msgs and len(table) == len(msgs)
        assert table.row(4321) == msgs[4321]
        assert kind.of(table) is table and list(kind.of(msgs)) == msgs
        assert list(kind.concat([table.take(slice(0, 10)), table.take(slice(10, None))])) == msgs
        assert list(table.take(table.step < 7)) == [m for m in msgs if m.step < 7]
        assert not any(c.flags.writeable for c in table.columns().values())
        assert len(kind.empty()) == 0 and list(kind.concat([])) == []
    with pytest.raises(KeyError):
        FateTable.of([msgspec.structs.replace(fates[0], fate="lost")])


def test_pair_index_and_repeats_equal_dicts_and_sets():
    rng = np.random.default_rng(MESSAGES_SEED)
    a, b = rng.integers(-3, 20, 400), rng.integers(-2, 6, 400)
    last = {}
    for r, pair in enumerate(zip(a.tolist(), b.tolist(), strict=True)):
        last[pair] = r
    qa, qb = rng.integers(-5, 25, 300), rng.integers(-4, 9, 300)
    want = [last.get(p, -1) for p in zip(qa.tolist(), qb.tolist(), strict=True)]
    assert PairIndex(a, b).find(qa, qb).tolist() == want
    assert PairIndex(a[:0], b[:0]).find(qa, qb).tolist() == [-1] * 300
    seen, twice = set(), []
    for pair in zip(a.tolist(), b.tolist(), strict=True):
        twice.append(pair in seen)
        seen.add(pair)
    assert repeats(a, b).tolist() == twice


def _reachable(root) -> dict[int, object]:
    seen, todo = {id(root): root}, [root]
    while todo:
        for r in gc.get_referents(todo.pop()):
            if id(r) not in seen and not isinstance(r, type):
                seen[id(r)] = r
                todo.append(r)
    return seen


def test_a_real_time_record_is_read_without_an_object_per_fate(tmp_path):
    """Nothing reachable from the run (its tables, `other`, every field) is a PacketFate or
    an AgentStep, and its tables are a fixed number of arrays whatever the steps."""
    sizes = []
    for steps in (40, 160):
        path = tmp_path / f"rt{steps}.mcap"
        record_realtime(_wedge("use", steps), path)
        run = read_run(path)
        kinds = {type(o) for o in _reachable(run).values()}
        assert PacketFate not in kinds and AgentStep not in kinds
        assert len(run.fates) > 6 * steps and len(run.agent_steps) == 7 * steps
        assert not any(k.endswith(("/fate", "/timing")) for k in run.other)
        sizes.append(len(_reachable(run.fates)) + len(_reachable(run.agent_steps)))
    assert sizes[0] == sizes[1]


def _stamped(src, dst, *, broken: bool) -> None:
    """`src` rewritten as a process run records it: monotonic clock, each arrived packet's
    hop stamps, each step's CPU time, the agents in processes; `broken`: a fate twice, an
    agent step left out and a packet used before it came (fate_problems must say so)."""
    rng = np.random.default_rng(STAMPS_SEED)
    with open(src, "rb") as f:
        reader = make_reader(f)
        run = next(m for m in reader.iter_metadata() if m.name == "run").metadata
        toml = next(m for m in reader.iter_metadata() if m.name == "scenario").metadata["toml"]
        msgs = [(c.topic, msgspec.json.decode(m.data), m.log_time)
                for _, c, m in reader.iter_messages(log_time_order=False)
                if c.topic not in names.DERIVED_TOPICS]  # fmt: skip
    info = {k: json.loads(v) for k, v in run.items()}  # McapLog wrote each as JSON
    info["timing"] = dict(info["timing"], clock="monotonic")
    info["processes"] = [[0], [1, 2], [3, 4, 5, 6]]
    out = []
    for topic, obj, t in msgs:
        if topic.endswith("/fate"):
            obj["clock"] = "monotonic"
            if "arrival_ns" in obj:
                trip = obj["arrival_ns"] - obj["sent_ns"]
                hold = int(rng.integers(0, trip // 2 + 1))
                obj["proxy_in_ns"] = obj["sent_ns"] + (trip - hold) // 3
                obj["proxy_out_ns"], obj["hold_ns"] = obj["proxy_in_ns"] + hold + 1000, hold
        elif topic.endswith("/timing"):
            obj["clock"], obj["cpu_ns"] = "monotonic", int(rng.integers(10**5, 10**7))
        out.append((topic, obj, t))
    if broken:
        fates = [j for j, (topic, obj, _) in enumerate(out) if topic.endswith("/fate")]
        out.insert(fates[7], out[fates[7]])  # a fate twice
        used = next(j for j in fates[20:] if "used" in out[j][1])
        out[used][1]["arrival_ns"] += 10**9  # used before it came (and late to its deadline)
        del out[next(j for j, m in enumerate(out) if m[0].endswith("agent/2/timing"))]
    with McapLog(dst, scenario_text=toml, run_info=info) as log:
        for topic, obj, t in out:
            log.write(topic, msgspec.json.encode(obj), t)


def _records(tmp_path):
    for late in ("use", "drop"):
        path = tmp_path / f"virtual-{late}.mcap"
        record_realtime(_wedge(late), path)
        yield path
        for broken in (False, True):
            stamped = tmp_path / f"stamped-{late}-{broken}.mcap"
            _stamped(path, stamped, broken=broken)
            yield stamped


def test_the_columns_give_what_the_objects_gave(tmp_path):
    """timing (with hops and CPU per process), fate_problems, the fates replay step by step,
    the replay's tally and the run summary: the columnar code on read_run's tables equals
    the object-based code on the record's messages, on each record."""
    for path in _records(tmp_path):
        run = read_run(path)
        fates, steps = legacy_fate_messages(path)
        assert len(fates) == len(run.fates) and len(steps) == len(run.agent_steps)
        assert timing_report(run) == legacy_timing_report(run, fates, steps), path.name
        problems = fate_problems(run.scenario, run.fates, run.agent_steps, run.steps)
        assert problems == legacy_fate_problems(run.scenario, fates, steps, run.steps)
        assert bool(problems) is ("True" in path.name), problems[:3]
        _same_replay(run, fates, steps)
        _same_tally(run, fates, steps)
        counts = counts_from_record(path)
        late = [f for f in fates if f.fate != "dropped"]
        assert counts.late_rate == sum(f.fate in ("late", "held") for f in late) / len(late)
        assert counts.missed == sum(a.missed for a in steps)


def _same_replay(run, fates, steps) -> None:
    T = run.steps
    want = LegacyRecordedTiming([f for f in fates if f.step < T], [a for a in steps
                                                                  if a.step < T], T)  # fmt: skip
    got = RecordedTiming(run.fates.take(run.fates.step < T),
                         run.agent_steps.take(run.agent_steps.step < T), T)  # fmt: skip
    offered = {i: None for i in run.scenario.agent_ids[1:]}
    for k in range(T):
        assert got.missed(k) == want.missed(k)
        assert got.step(k, offered, None) == want.step(k, offered, None)
    assert got.finish() == want.finish()


def _same_tally(run, fates, steps) -> None:
    got, _ = timing_tally(run)
    want = TimingTally(got.scenario, history=max(1, run.steps))
    for f in fates:
        want.on_fate(f)
    for a in steps:
        want.on_step(a)
    for k in (run.steps // 3, run.steps - 1, None):
        assert repr(got.view(k)) == repr(want.view(k))  # (NaN where no figure)


def test_a_packet_used_before_its_step_is_refused_as_before(tmp_path):
    path = tmp_path / "rt.mcap"
    record_realtime(_wedge("use", 30), path)
    run = read_run(path)
    fates = list(run.fates)
    j = next(j for j, f in enumerate(fates) if f.used is not None and f.step > 3)
    fates[j] = msgspec.structs.replace(fates[j], used=fates[j].step - 2)
    with pytest.raises(RunFileError) as want:
        LegacyRecordedTiming(fates, list(run.agent_steps), 30)
    with pytest.raises(RunFileError, match=r"^fates: the packet of step \d+ from \d+ to \d+ is "):
        RecordedTiming(FateTable.of(fates), run.agent_steps, 30)
    with pytest.raises(RunFileError) as got:
        RecordedTiming(fates, run.agent_steps, 30)
    assert str(got.value) == str(want.value)
