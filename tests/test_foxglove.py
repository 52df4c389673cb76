"""The Foxglove-native channels (testudo/logformat/foxglove.py) against Foxglove's schemas.

Foxglove's JSON schemas come from the npm package @foxglove/schemas (pinned in
tests/foxglove_schemas/package-lock.json, installed by scripts/ensure-foxglove-schemas.sh);
every message on the derived channels is validated with the `jsonschema` package, and its
numbers are checked against the run's own record.
"""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from conftest import ROOT
from mcap.reader import make_reader

from testudo.analysis.reader import read_run
from testudo.logformat import names
from testudo.logformat.foxglove import FRAME_ID, SCENE_HZ, DerivedChannels, scene_schema
from testudo.model.messages import Formation, ProxyStep, State, encode, json_schema
from testudo.model.scenario import load_scenario
from testudo.network.session import free_port
from testudo.network.simulated import record_run


@pytest.fixture(scope="module")
def published() -> dict:
    """Foxglove's JSON schemas by message name (SceneUpdate, PosesInFrame, ...)."""
    subprocess.run(["bash", str(ROOT / "scripts" / "ensure-foxglove-schemas.sh")], check=True)
    return json.loads((ROOT / "tests" / "foxglove_schemas" / "schemas.json").read_text())


def derived_messages(path: Path) -> dict[str, list[tuple[str, str, int, dict]]]:
    """(schema name, schema encoding, log time, message) on each derived topic."""
    out: dict[str, list] = {t: [] for t in names.DERIVED_TOPICS}
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(topics=list(names.DERIVED_TOPICS)):
            assert channel.message_encoding == "json"
            out[channel.topic].append(
                (schema.name, schema.encoding, msg.log_time, json.loads(msg.data))
            )
    return out


@pytest.fixture(scope="module", params=["paper-example-2-robust", "formation-wedge"])
def recorded(request, tmp_path_factory):
    sc = load_scenario(request.param).with_overrides(steps=150)
    path = tmp_path_factory.mktemp("fox") / "run.mcap"
    record_run(sc, path)
    return sc, path


def test_every_scene_message_is_a_valid_foxglove_scene_update(published, recorded):
    sc, path = recorded
    assert scene_schema() == published["SceneUpdate"]  # the shipped copy is Foxglove's own
    validator = jsonschema.Draft202012Validator(published["SceneUpdate"])
    scenes = derived_messages(path)[names.SCENE_TOPIC]
    assert len(scenes) == sc.run.steps  # dt = 0.1 s of log time: below the 60 Hz limit
    run = read_run(path)
    i, j = sc.view.components
    for name, encoding, _t, msg in scenes:
        assert (name, encoding) == ("foxglove.SceneUpdate", "jsonschema")
        validator.validate(msg)
        ents = {e["id"]: e for e in msg["entities"]}
        assert {f"agent/{a.id}" for a in sc.agents} | {"formation", "graph"} == set(ents)
        k = int(ents["agent/0"]["metadata"][0]["value"])
        for a in sc.agents:
            e = ents[f"agent/{a.id}"]
            assert e["frame_id"] == FRAME_ID
            pos = e["spheres"][0]["pose"]["position"]
            want = run.x[k, a.id] - run.x[k, 0]  # the leader's frame, from the record
            assert (pos["x"], pos["y"]) == (want[i], want[j])
            red = e["spheres"][0]["color"]["r"] > 0.8 and a.id > 0
            assert red == bool(run.attacked[k, a.id])
        n_lines = len(ents["graph"]["lines"][0]["points"])
        assert n_lines == 2 * len(sc.edges)


def test_every_formation_message_matches_its_schema_and_the_record(recorded):
    sc, path = recorded
    validator = jsonschema.Draft202012Validator(json_schema(Formation))
    msgs = derived_messages(path)[names.FORMATION_TOPIC]
    run = read_run(path)
    assert [m[3]["step"] for m in msgs] == list(range(sc.run.steps))
    offsets = np.array([a.offset for a in sc.agents])
    for name, encoding, _t, msg in msgs:
        assert (name, encoding) == ("testudo.Formation", "jsonschema")
        validator.validate(msg)
        k = msg["step"]
        e = ((run.z[k, 1:] - run.z[k, 0] - offsets[1:]) ** 2).sum(axis=1)
        np.testing.assert_allclose(msg["errors"], e, rtol=1e-12)
        assert math.isclose(msg["mean_error"], e.mean(), rel_tol=1e-12)
        assert msg["attacked"] == run.attacked[k].astype(int).tolist()


def test_scenes_are_rate_limited_to_60_per_second_of_log_time(published):
    sc = load_scenario("formation-wedge").with_overrides(steps=1000)
    d = DerivedChannels(sc, "r")
    validator = jsonschema.Draft202012Validator(published["SceneUpdate"])
    x = [0.0] * sc.dynamics.n
    scene_steps, formation_steps = [], []
    for k in range(1000):  # one step per millisecond: far above 60 Hz
        ns = k * 1_000_000
        out = d.feed(names.proxy_step("r"), encode(ProxyStep(k, [], 0, 0, 0)), ns)
        for a in sc.agents:
            rec = State(k, a.id, x, x, x, [0.0] * sc.dynamics.m)
            out += d.feed(names.state("r", a.id), encode(rec), ns)
        for topic, data in out:
            if topic == names.SCENE_TOPIC:
                validator.validate(json.loads(data))
                scene_steps.append(k)
            else:
                formation_steps.append(json.loads(data)["step"])
    period = 1e9 / SCENE_HZ
    want, next_ns = [], -1.0
    for k in range(1000):
        if k * 1e6 >= next_ns or k == 999:
            want.append(k)
            next_ns = k * 1e6 + round(period)
    assert scene_steps == want == formation_steps and len(want) <= 1 * SCENE_HZ + 1


def test_a_diverged_step_writes_no_scene_but_its_formation(published):
    sc = load_scenario("formation-wedge").with_overrides(steps=3)
    d = DerivedChannels(sc, "r")
    big = [math.inf, 0.0, 0.0, 0.0]  # written as null, read back as NaN
    out = d.feed(names.proxy_step("r"), encode(ProxyStep(0, [], 0, 0, 0)), 0)
    for a in sc.agents:
        x = big if a.id == 1 else [0.0] * 4
        out += d.feed(names.state("r", a.id), encode(State(0, a.id, x, x, x, [0.0, 0.0])), 0)
    assert [t for t, _ in out] == [names.FORMATION_TOPIC]  # NaN is no JSON number
    msg = json.loads(out[0][1])
    jsonschema.validate(msg, json_schema(Formation))
    assert msg["errors"][0] is None and msg["mean_error"] is None


def test_the_shipped_layout_shows_the_derived_channels():
    layout = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
    kinds = sorted(p.split("!")[0] for p in panels)
    assert kinds == ["3D", "Plot", "Plot", "RawMessages"]
    three_d = panels["3D!formation"]
    assert three_d["topics"] == {names.SCENE_TOPIC: {"visible": True}}
    assert three_d["followTf"] == FRAME_ID
    paths = [p["value"] for k, c in panels.items() if k.startswith("Plot") for p in c["paths"]]
    paths.append(panels["RawMessages!formation"]["topicPath"])
    fields = set(Formation.__struct_fields__)
    for p in paths:
        topic, _, field = p.partition(".")
        assert topic == names.FORMATION_TOPIC and field.split("[")[0] in fields | {""}, p


@pytest.mark.zenoh
def test_the_recorder_of_a_real_run_writes_valid_derived_channels(published, tmp_path):
    """`testudo run` (processes over Zenoh, the recorder's own clock): every message valid."""
    cmd = [sys.executable, "-P", "-m", "testudo", "run", "paper-example-1-robust"]
    cmd += ["--steps", "60", "--out", str(tmp_path / "out"), "--no-dashboard", "--quiet"]
    cmd += ["--port", str(free_port())]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    path = tmp_path / "out" / "run.mcap"
    msgs = derived_messages(path)
    run = read_run(path)
    scene = jsonschema.Draft202012Validator(published["SceneUpdate"])
    formation = jsonschema.Draft202012Validator(json_schema(Formation))
    chosen = [m[3]["step"] for m in msgs[names.FORMATION_TOPIC]]
    assert 1 <= len(chosen) <= 60 and chosen[-1] == 59  # the last step always
    assert all(a < b for a, b in itertools.pairwise(chosen))
    # the chosen steps' first messages are >= 1/60 s of log time apart (all but the last)
    first = {}
    with open(path, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages(log_time_order=True):
            if ch.topic in (
                names.proxy_step(run.run_id),
                *(names.state(run.run_id, i) for i in range(7)),
            ):
                first.setdefault(json.loads(m.data)["step"], m.log_time)
    starts = [first[k] for k in chosen[:-1]]
    assert all(b - a >= round(1e9 / SCENE_HZ) for a, b in itertools.pairwise(starts))
    for _n, _e, _t, m in msgs[names.FORMATION_TOPIC]:
        formation.validate(m)
        assert m["attacked"] == run.attacked[m["step"]].astype(int).tolist()
    steps = []
    for _n, _e, _t, m in msgs[names.SCENE_TOPIC]:
        scene.validate(m)
        steps.append(int(m["entities"][0]["metadata"][0]["value"]))
    assert steps == chosen  # a scene for every chosen step
