"""Post-hoc analysis of run.mcap (analysis/, `testudo analyze`, `testudo compare`).

Every number is checked against an independent computation: the state and proxy channels
decoded here with mcap's seeking reader, the simulator's own trajectory, closed forms.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import re
import struct
import time
from pathlib import Path

import matplotlib.axes
import msgspec
import numpy as np
import pytest
from conftest import ROOT, plane_text
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import Writer

from testudo.agents.measures import consensus_error, offsets_of
from testudo.analysis.export import export_csv
from testudo.analysis.metrics import analyse
from testudo.analysis.plots import all_figures, figure_states, plane_positions
from testudo.analysis.reader import read_run
from testudo.frontend.cli import main
from testudo.logformat import names
from testudo.logformat.mcap_log import McapLog
from testudo.model.errors import RunFileError
from testudo.model.scenario import load_scenario, parse_scenario
from testudo.network.simulated import record_run

# Single integrators in the plane (A = B = C = I): stable with G = 0.3 I; follower 3 is cut
# off for steps 250..289 (an attack window beyond the burst bound d = 3).
PLANE = plane_text(steps=400, window=(250, 290))
MSGS_PER_STEP = 4 + 3 + 1 + 4  # packets, inboxes, proxy/step, states (record_run's order)


def plane(comp: str = "predict"):
    return parse_scenario(PLANE.replace("COMP", comp), f"plane-{comp}")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    sc = plane()
    path = tmp_path_factory.mktemp("run") / "run.mcap"
    tr = record_run(sc, path)
    return sc, path, tr


def _decode(path: Path) -> dict[str, list[dict]]:
    """Every message of a finished file by topic, with mcap's seeking reader."""
    out: dict[str, list[dict]] = {}
    with open(path, "rb") as f:
        for _, channel, msg in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append(json.loads(msg.data))
    return out


def _png_size(path: Path) -> tuple[int, int]:
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


# ---------------------------------------------------------------------------------------------
# Metrics against independent computations


def test_consensus_error_equals_direct_computation(recorded):
    sc, path, tr = recorded
    m = analyse(read_run(path))
    assert m["steps"] == sc.run.steps and m["complete"] and m["warnings"] == []
    topics = _decode(path)
    z = np.zeros((sc.run.steps, len(sc.agents), 2))
    for i in sc.agent_ids:
        for o in topics[names.state("sim", i)]:
            z[o["step"], i] = o["z"]
    direct = [
        np.mean([np.sum((z[k, i] - z[k, 0] - sc.agents[i].offset) ** 2) for i in (1, 2, 3)])
        for k in range(sc.run.steps)
    ]
    np.testing.assert_allclose(m["ms_consensus_error"], direct, rtol=1e-12, atol=0)
    np.testing.assert_allclose(
        m["ms_consensus_error"], consensus_error(tr.z, offsets_of(sc)), rtol=1e-12, atol=0
    )
    assert m["noise_floor"] == pytest.approx(np.mean(direct[300:]), rel=1e-12)
    assert not m["diverged"]


def test_attack_statistics_equal_the_proxy_channel(recorded):
    _, path, tr = recorded
    m = analyse(read_run(path))
    steps = sorted(_decode(path)[names.proxy_step("sim")], key=lambda o: o["step"])
    for i in (1, 2, 3):
        bits = "".join("1" if i in o["attacked"] else "0" for o in steps)
        longest = max((len(r) for r in re.findall("1+", bits)), default=0)
        assert m["per_agent"][str(i)]["attack_rate"] == bits.count("1") / len(bits)
        assert m["per_agent"][str(i)]["max_burst"] == longest
        assert bits == "".join("1" if a else "0" for a in tr.attacked[:, i])
    # The window is 40 steps on agent 3, the Bernoulli part never exceeds d = 3 elsewhere.
    assert m["per_agent"]["3"]["max_burst"] >= 40
    assert m["per_agent"]["1"]["max_burst"] <= 3 and m["per_agent"]["2"]["max_burst"] <= 3
    assert m["proxy"]["balanced"]
    assert m["proxy"]["dropped"] == sum(o["dropped"] for o in steps)


def test_message_counts_equal_the_inbox_channel(recorded):
    sc, path, _ = recorded
    m = analyse(read_run(path))
    topics = _decode(path)
    for r in (1, 2, 3):
        inbox = topics[names.inbox("sim", r)]
        row = m["per_agent"][str(r)]["messages"]
        assert row["delivered"] == sum(len(o["packets"]) for o in inbox)
        assert row["dropped"] == sum(len(o["dropped"]) for o in inbox)
        assert row["sent_to"] == len(sc.in_neighbours(r)) * sc.run.steps
        assert row["missing"] == 0
    assert m["per_agent"]["0"]["messages"]["published"] == sc.run.steps


def test_estimation_rmse_and_theorem_verdict(recorded):
    sc, path, tr = recorded
    m = analyse(read_run(path))
    for i in sc.agent_ids:
        want = np.sqrt(np.mean(np.sum((tr.x_hat[:, i] - tr.z[:, i]) ** 2, axis=1)))
        assert m["per_agent"][str(i)]["estimation_rmse"] == pytest.approx(want, rel=1e-12)
    th = m["theorem1"]
    assert set(th) >= {"available"}
    if th["available"]:  # A_x = I - 0.3 (L + diag b) (x) I: block-triangular, rho = 0.7
        assert th["schur"] and th["rho_closed_loop"] == pytest.approx(0.7, abs=1e-12)


def test_formation_lost_and_regained_under_a_long_blackout(tmp_path):
    """With compensation "none" the 40-step cut of agent 3 (steps 250..289) throws it out."""
    sc = plane("none")
    tr = record_run(sc, tmp_path / "none.mcap")
    m = analyse(read_run(tmp_path / "none.mcap"))
    f3 = m["per_agent"]["3"]["formation"]
    e3 = np.sum((tr.z[:, 3] - tr.z[:, 0] - sc.agents[3].offset) ** 2, axis=1)
    assert f3["threshold"] == pytest.approx(10 * np.mean(e3[300:]), rel=1e-12)
    out = np.flatnonzero(e3 > f3["threshold"])
    late = out[out > f3["settled_at"]]
    assert late.size and 250 <= late[0] < 290, late
    first = f3["lost"][0]
    assert first[0] == late[0]
    assert first[1] is not None and 290 <= first[1] < 320  # regained once packets flow again
    assert np.all(e3[first[0] : first[1]] > f3["threshold"])
    assert e3[first[1]] <= f3["threshold"]


def test_plane_positions_integrate_speed_and_heading(recorded):
    """speed_heading: p(k+1) = p(k) + dt v (cos theta, sin theta); v = 2, theta = pi/2."""
    _, path, _ = recorded
    run = read_run(path)
    sc = parse_scenario(PLANE.replace("COMP", "predict").replace("position =", "speed_heading ="))
    x = np.zeros_like(run.x)
    x[:, :, 0], x[:, :, 1] = 2.0, np.pi / 2
    p, how = plane_positions(dataclasses.replace(run, scenario=sc, x=x))
    k = np.arange(run.steps)
    np.testing.assert_allclose(p[:, 2, 1], 2.0 * 0.1 * k, rtol=0, atol=1e-12)
    np.testing.assert_allclose(p[:, 2, 0], 0.0, atol=1e-12)
    assert "speed" in how
    q, _ = plane_positions(run)  # position = [0, 1]: the true state itself
    np.testing.assert_array_equal(q, run.x[:, :, [0, 1]])


# ---------------------------------------------------------------------------------------------
# Outputs: figures, report, tables


@pytest.mark.slow
def test_figures_are_pngs_of_the_expected_size(recorded, tmp_path):
    _, path, _ = recorded
    run = read_run(path)
    figs = all_figures(run, analyse(run), tmp_path / "figs")
    # a lockstep record: the loss timeline, no latency histogram (docs/realtime.md)
    assert set(figs) == {"formation", "states", "consensus", "attacks", "blackout", "losses"}
    assert _png_size(figs["formation"]) == (600, 600)
    assert _png_size(figs["losses"]) == (800, 450)
    assert _png_size(figs["consensus"]) == (800, 450)
    assert _png_size(figs["blackout"]) == (800, 450)
    assert _png_size(figs["states"]) == (800, round(100 * (2 * 2.2 + 0.6)))
    assert _png_size(figs["attacks"]) == (800, round(100 * (0.4 * 4 + 1.2)))


def test_report_is_one_self_contained_file(recorded, tmp_path):
    _, path, _ = recorded
    out = tmp_path / "report"
    assert main(["analyze", str(path), "--report", str(out / "r.html")]) == 0
    assert [p.name for p in out.iterdir()] == ["r.html"]
    text = (out / "r.html").read_text()
    srcs = re.findall(r"src='([^']*)'", text) + re.findall(r'src="([^"]*)"', text)
    # six figures: the five of old and the loss timeline (a lockstep run: no latency histogram)
    assert len(srcs) == 6 and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert not re.search(r"href=|<link|<script|url\(|https?://", text)
    assert "compensation = &quot;predict&quot;" in text  # the scenario, escaped
    assert "Theorem 1" in text


def test_exported_tables_round_trip(recorded, tmp_path):
    sc, path, _ = recorded
    run = read_run(path)
    files = export_csv(run, tmp_path / "csv")
    with open(files["states"]) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == sc.run.steps * len(sc.agents)
    for name, arr in (("x", run.x), ("z", run.z), ("x_hat", run.x_hat), ("u", run.u)):
        back = np.zeros_like(arr)
        for r in rows:
            for c in range(arr.shape[2]):
                back[int(r["step"]), int(r["agent"]), c] = float(r[f"{name}{c}"])
        np.testing.assert_array_equal(back, arr)
    att = np.zeros_like(run.attacked)
    for r in rows:
        att[int(r["step"]), int(r["agent"])] = r["attacked"] == "1"
    np.testing.assert_array_equal(att, run.attacked)
    with open(files["messages"]) as f:
        msgs = list(csv.DictReader(f))
    assert len(msgs) == sc.run.steps * len(sc.edges)
    m = analyse(run)
    for r in (1, 2, 3):
        mine = [x["fate"] for x in msgs if x["receiver"] == str(r)]
        assert mine.count("delivered") == m["per_agent"][str(r)]["messages"]["delivered"]
        assert mine.count("dropped") == m["per_agent"][str(r)]["messages"]["dropped"]


def test_cli_json_has_the_contract_keys(recorded, capsys):
    sc, path, _ = recorded
    assert main(["analyze", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["steps"] == sc.run.steps and len(out["ms_consensus_error"]) == sc.run.steps
    assert set(out["per_agent"]) == {"0", "1", "2", "3"}
    assert {"attack_rate", "max_burst"} <= set(out["per_agent"]["2"])


# ---------------------------------------------------------------------------------------------
# Robust reading: cut files, segments, files that are not runs


def test_file_cut_short_is_salvaged_to_the_last_complete_chunk(recorded, tmp_path):
    sc, path, _ = recorded
    data = path.read_bytes()
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    cut = len(data) * 3 // 5
    whole = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    end = max(c.message_end_time for c in whole)
    dt_ns = round(sc.run.dt * 1e9)
    # Step k is complete when its last message (log time k dt + 11) is in a whole chunk.
    expected = sum(1 for k in range(sc.run.steps) if k * dt_ns + MSGS_PER_STEP - 1 <= end)
    assert 0 < expected < sc.run.steps
    cut_path = tmp_path / "cut.mcap"
    cut_path.write_bytes(data[:cut])
    # The seeking reader refuses it (with whichever error).
    with pytest.raises(Exception), open(cut_path, "rb") as f:  # noqa: B017
        list(make_reader(f).iter_messages())
    run = read_run(cut_path)
    assert run.steps == expected and not run.complete
    assert any(f"salvaged {expected} complete steps" in w for w in run.warnings)
    full = read_run(path)
    np.testing.assert_array_equal(run.z, full.z[:expected])


def test_writer_never_closed_is_salvaged(recorded, tmp_path, capsys):
    """A McapLog left open (its process killed): the flushed chunks are what remains."""
    sc, path, _ = recorded
    log = McapLog(tmp_path / "open.mcap", scenario_text=sc.text, run_info={"run_id": "sim"})
    with open(path, "rb") as f:
        for _, channel, msg in make_reader(f).iter_messages():
            if channel.topic not in names.DERIVED_TOPICS:  # the run's own channels only
                log.write(channel.topic, msg.data, msg.log_time)
    # Independent count: what mcap's own non-seeking reader gets before the break.
    got = 0
    with open(tmp_path / "open.mcap", "rb") as f, pytest.raises(Exception):  # noqa: B017
        for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
            got += 1
    assert 0 < got < sc.run.steps * MSGS_PER_STEP
    run = read_run(tmp_path / "open.mcap")
    assert run.steps == got // MSGS_PER_STEP and run.messages == got
    assert main(["analyze", str(tmp_path / "open.mcap")]) == 0
    err = capsys.readouterr().err
    assert f"warning: salvaged {got // MSGS_PER_STEP} complete steps" in err
    log._file.close()  # the test's own handle; the file stays unfinished


def test_segments_are_read_together(recorded, tmp_path):
    sc, path, _ = recorded
    seg_dir = tmp_path / "segments"
    seg_dir.mkdir()
    logs = [
        McapLog(seg_dir / name, scenario_text=sc.text, run_info={"run_id": "sim", "steps": 400})
        for name in ("run.mcap", "run.001.mcap", "run.002.mcap")
    ]
    with open(path, "rb") as f:
        for _, channel, msg in make_reader(f).iter_messages():
            if channel.topic in names.DERIVED_TOPICS:
                continue  # derived for Foxglove; a SceneUpdate has its step in its metadata
            step = json.loads(msg.data)["step"]
            logs[min(step // 150, 2)].write(channel.topic, msg.data, msg.log_time)
    for log in logs:
        log.close()
    whole, parts = read_run(path), read_run(seg_dir)
    assert parts.steps == sc.run.steps and parts.complete
    assert [Path(p).name for p in parts.paths] == ["run.mcap", "run.001.mcap", "run.002.mcap"]
    np.testing.assert_array_equal(parts.z, whole.z)
    np.testing.assert_array_equal(parts.fate, whole.fate)


def test_not_mcap_and_foreign_mcap_are_one_line_errors(tmp_path, capsys):
    text = tmp_path / "notes.mcap"
    text.write_text("hello, this is not a recording\n")
    with pytest.raises(RunFileError, match=r"notes\.mcap: not an MCAP file"):
        read_run(text)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RunFileError, match=r"empty or not an MCAP file \(0 bytes\)"):
        read_run(empty)
    foreign = tmp_path / "camera.mcap"
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="other")
        sid = w.register_schema(name="Img", encoding="jsonschema", data=b'{"type":"object"}')
        cid = w.register_channel(topic="/camera/image", message_encoding="json", schema_id=sid)
        w.add_message(channel_id=cid, log_time=1, publish_time=1, data=b'{"w": 2}')
        w.finish()
    with pytest.raises(RunFileError, match="no testudo channels"):
        read_run(foreign)
    with pytest.raises(RunFileError, match="no such file"):
        read_run(tmp_path / "missing.mcap")
    assert main(["analyze", str(foreign)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no testudo channels" in err and "Traceback" not in err


# ---------------------------------------------------------------------------------------------
# compare, and a long run


@pytest.mark.slow
def test_compare_predict_hold_none_under_one_attack_sequence(tmp_path, capsys):
    paths = []
    for comp in ("predict", "hold", "none"):
        paths.append(tmp_path / f"{comp}.mcap")
        record_run(plane(comp), paths[-1])
    args = ["compare", *map(str, paths), "--json", "--plots", str(tmp_path / "cmp")]
    assert main(args) == 0
    runs = json.loads(capsys.readouterr().out)["runs"]
    assert [r["compensation"] for r in runs] == ["predict", "hold", "none"]
    for key in ("attack_rate", "max_burst"):  # one seed: the same attack sequence
        assert len({r["per_agent"]["3"][key] for r in runs}) == 1
    pred = [r["per_agent"]["3"]["blackout"]["prediction_rmse"] for r in runs]
    assert pred[0] < pred[2]  # the leader input carries the drift through the blackout
    assert _png_size(tmp_path / "cmp" / "compare.png") == (800, 450)
    assert main(["compare", str(paths[0])]) == 2
    assert "at least two runs" in capsys.readouterr().err


def _tiled(path: Path, text: str, short: Path, tiles: int) -> None:
    """`short`'s messages (no derived channels) written `tiles` times, steps shifted by 1,000
    a tile, under the scenario `text` and a bare run_info."""
    with McapLog(path, scenario_text=text, run_info={"run_id": "sim"}) as log:
        with open(short, "rb") as f:
            msgs = [
                (c.topic, msgspec.json.decode(m.data), m.log_time)
                for _, c, m in make_reader(f).iter_messages()
                if c.topic not in names.DERIVED_TOPICS
            ]
        for r in range(tiles):
            for topic, obj, t in msgs:
                obj = dict(obj, step=obj["step"] + 1000 * r)
                if "packets" in obj:  # an inbox: its packets are of the same steps
                    obj["packets"] = [dict(p, step=p["step"] + 1000 * r) for p in obj["packets"]]
                    obj["drops"] = [[s, k + 1000 * r, by] for s, k, by in obj.get("drops", [])]
                log.write(topic, msgspec.json.encode(obj), t + r * 10**11)


@pytest.mark.slow
@pytest.mark.read_alike_skip("long.mcap")  # tile.mcap is its shape, at a tenth of the size
def test_long_run_reads_in_seconds(tmp_path, capsys):
    """10,000 steps of the 7-agent wedge (210k messages); the time is reported, not asserted.

    To keep the test fast the file is a 1,000-step recorded run tiled ten times (steps
    shifted): the same channels, sizes and message count as a real 10,000-step run. One tile
    of it, written the same way, is left for the read-alike check (tests/conftest.py).
    """
    sc = load_scenario(ROOT / "scenarios" / "formation-wedge.toml").with_overrides(steps=1000)
    short = tmp_path / "short.mcap"
    record_run(sc, short)
    path = tmp_path / "long.mcap"
    _tiled(path, sc.with_overrides(steps=10_000).text, short, 10)
    _tiled(tmp_path / "tile.mcap", sc.text, short, 1)
    t0 = time.perf_counter()
    run = read_run(path)
    t1 = time.perf_counter()
    m = analyse(run)
    t2 = time.perf_counter()
    assert run.steps == 10_000 and run.messages == 10_000 * (7 + 6 + 1 + 7)
    assert len(m["ms_consensus_error"]) == 10_000
    np.testing.assert_array_equal(run.z[7000:8000], read_run(short).z)
    with capsys.disabled():
        print(
            f"\n[long run] read {t1 - t0:.2f} s, metrics {t2 - t1:.2f} s "
            f"({run.messages} messages, {path.stat().st_size / 1e6:.1f} MB)"
        )


@pytest.mark.zenoh
def test_a_run_recorded_by_the_runtime(tmp_path):
    """`testudo run` (separate processes over Zenoh): the analysis equals the simulator's."""
    import subprocess
    import sys

    from testudo.agents.simulate import run_once
    from testudo.network.session import free_port

    scenario = tmp_path / "plane.toml"
    scenario.write_text(PLANE.replace("COMP", "predict"))
    cmd = [sys.executable, "-m", "testudo", "run", str(scenario), "--steps", "80"]
    cmd += ["--out", str(tmp_path / "out"), "--no-dashboard", "--quiet"]
    cmd += ["--port", str(free_port())]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    path = tmp_path / "out" / "run.mcap"
    m = analyse(read_run(path))
    assert m["source"] != "simulate" and m["steps"] == 80 and m["complete"]
    sc = plane().with_overrides(steps=80)
    np.testing.assert_allclose(
        m["ms_consensus_error"], consensus_error(run_once(sc).z, offsets_of(sc)), atol=1e-9
    )
    steps = sorted(_decode(path)[names.proxy_step(m["run_id"])], key=lambda o: o["step"])
    for i in (1, 2, 3):
        flags = np.array([i in o["attacked"] for o in steps])
        assert m["per_agent"][str(i)]["attack_rate"] == flags.mean()
        assert m["per_agent"][str(i)]["max_burst"] == max(
            (len(r) for r in re.findall("1+", "".join("1" if f else "0" for f in flags))),
            default=0,
        )


def test_named_states_label_tables_and_figures(tmp_path, monkeypatch):
    text = PLANE.replace("COMP", "predict").replace("steps = 400", "steps = 20")
    text = text.replace("position = [0, 1]", 'position = [0, 1]\nstate_names = ["east", "north"]')
    sc = parse_scenario(text, "named")
    record_run(sc, tmp_path / "run.mcap")
    run = read_run(tmp_path / "run.mcap")
    assert run.scenario.state_labels == ("east", "north")  # the names travel in the record
    files = export_csv(run, tmp_path / "csv")
    with open(files["states"]) as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[4:] == [
        *("x_east", "x_north", "z_east", "z_north", "x_hat_east", "x_hat_north"),
        *("u0", "u1"),
    ]
    assert float(rows[5]["x_north"]) == run.x[int(rows[5]["step"]), int(rows[5]["agent"]), 1]
    labels: list[str] = []
    real = matplotlib.axes.Axes.set_ylabel
    monkeypatch.setattr(
        matplotlib.axes.Axes, "set_ylabel", lambda ax, s, **kw: labels.append(s) or real(ax, s)
    )
    figure_states(run, tmp_path / "states.png")
    assert labels == ["east", "north"]
