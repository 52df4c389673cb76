"""Deception attacks (agents/deception.py): the keys, their checks and the exact record."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT
from test_runtime import cli, read_mcap

from testudo.agents.dos import AttackModel
from testudo.agents.simulate import run_once
from testudo.model.errors import CommandError, ScenarioError
from testudo.model.messages import Packet, SwitchModel, TuneModel
from testudo.model.scenario import load_scenario
from testudo.network.simulated import record_run

BASE = ROOT / "scenarios" / "paper-example-1-designed.toml"


def scenario(tmp_path: Path, extra: str, name: str = "dec") -> Path:
    text = BASE.read_text().replace("probability = 0.6", "probability = 0.2") + extra
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def inbox_truth(msgs, receiver: int) -> list[dict]:
    out = []
    for m in sorted(msgs[("agent", str(receiver), "inbox")], key=lambda m: m["step"]):
        out.extend(m.get("deceived", []))
    return out


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ("[[attack.inject]]\ntargets = [2]\nvalue = [0.5]\n",
         r"dec\.toml: attack\.inject\[0\]\.value: expected 2 numbers"),
        ("[[attack.replay]]\nsenders = [2]\ncapture = [50, 50]\nstart = 60\n",
         r"dec\.toml: attack\.replay\[0\]\.capture: \[50, 50\) is empty"),
        ("[[attack.replay]]\nsenders = [2]\ncapture = [50, 100]\nstart = 60\n",
         r"dec\.toml: attack\.replay\[0\]\.capture: \[50, 100\) must end by start \(60\)"),
        ("[[attack.replay]]\nsenders = [2]\ntargets = [5]\ncapture = [0, 10]\nstart = 60\n",
         r"dec\.toml: attack\.replay\[0\]\.targets: 5 hears none of the senders \[2\]"),
        ("[[attack.inject]]\nsenders = [9]\nvalue = [0.5, 0]\n",
         r"dec\.toml: attack\.inject\[0\]\.senders: 9 is not an agent id"),
        ('[[attack.inject]]\nmode = "noise"\nvalue = [-1, 0]\n',
         r"dec\.toml: attack\.inject\[0\]\.value: noise variances must be >= 0"),
    ],
)  # fmt: skip
def test_bad_deception_keys_name_file_and_key(tmp_path, extra, match):
    with pytest.raises(ScenarioError, match=match):
        load_scenario(scenario(tmp_path, extra))


@pytest.mark.process
def test_bad_value_is_one_line_and_exit_status_2(tmp_path):
    path = scenario(tmp_path, "[[attack.inject]]\ntargets = [2]\nvalue = [0.5]\n")
    out = subprocess.run(cli("check", str(path)), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "attack.inject[0].value" in lines[0] and "dec.toml" in lines[0]


def test_offset_and_ramp_records_are_exact(tmp_path):
    path = scenario(tmp_path, """
[[attack.inject]]
targets = [2]
start = 10
stop = 40
value = [0.5, -0.25]

[[attack.inject]]
senders = [4]
start = 5
mode = "ramp"
value = [0.01, -0.02]
probability = 0.7
""")  # fmt: skip
    sc = load_scenario(path).with_overrides(steps=60)
    record_run(sc, tmp_path / "sim.mcap")
    msgs = read_mcap(tmp_path / "sim.mcap")
    offset = inbox_truth(msgs, 2)  # agent 2 hears only agent 1
    assert [t["step"] for t in offset] == list(range(10, 40))
    for t in offset:
        assert t["attacks"] == ["inject[0]"] and t["sender"] == 1
        want = [a + b for a, b in zip(t["sent"]["x_hat"], [0.5, -0.25], strict=True)]
        assert t["delivered"]["x_hat"] == want
        assert t["delivered"]["u_prev"] == t["sent"]["u_prev"]
    ramp = inbox_truth(msgs, 5)  # agent 5 hears only agent 4
    steps = [t["step"] for t in ramp]
    assert all(5 <= k < 60 for k in steps)
    assert 0.5 < len(steps) / 55 < 0.9  # probability 0.7 per packet
    for t in ramp:
        added = np.subtract(t["delivered"]["x_hat"], t["sent"]["x_hat"])
        np.testing.assert_allclose(added, np.multiply([0.01, -0.02], t["step"] - 5), atol=1e-12)
    # the delivered packet is what the receiver used: the inbox holds it, not the sent one
    for m in msgs[("agent", "2", "inbox")]:
        for t in m.get("deceived", []):
            assert t["delivered"] in m["packets"] or t["sender"] in m["dropped"]


def test_replay_delivers_the_captured_packets_in_order_looped(tmp_path):
    path = scenario(tmp_path, """
[[attack.replay]]
senders = [2]
targets = [3]
capture = [5, 9]
start = 20
stop = 45
""")  # fmt: skip
    sc = load_scenario(path).with_overrides(steps=60)
    record_run(sc, tmp_path / "sim.mcap")
    msgs = read_mcap(tmp_path / "sim.mcap")
    sent = {m["step"]: m for m in msgs[("agent", "2", "packet")]}
    truth = inbox_truth(msgs, 3)
    assert [t["step"] for t in truth] == list(range(20, 45))
    for t in truth:
        k = t["step"]
        src = 5 + (k - 20) % 4
        assert t["source"] == src and t["attacks"] == ["replay[0]"]
        assert t["sent"] == sent[k]
        assert t["delivered"] == {**sent[src], "step": k}
    assert not inbox_truth(msgs, 1)  # agent 1 hears 2 as well, but is no target


def test_injection_moves_the_loop_and_is_reproducible(tmp_path):
    extra = '[[attack.inject]]\nsenders = [0]\nmode = "noise"\nvalue = [0.04, 0.04]\n'
    sc = load_scenario(scenario(tmp_path, extra)).with_overrides(steps=80)
    a, b = run_once(sc), run_once(sc)
    np.testing.assert_array_equal(a.x, b.x)
    plain = run_once(sc.dos_only())
    np.testing.assert_array_equal(plain.x[:1], a.x[:1])
    assert not np.array_equal(plain.x, a.x)


def test_live_commands_start_stop_and_retune_each_attack(tmp_path):
    path = scenario(tmp_path, """
[[attack.inject]]
name = "push"
targets = [4]
value = [0.0, 0.0]
[[attack.replay]]
senders = [2]
targets = [3]
capture = [0, 3]
start = 5
""")  # fmt: skip
    sc = load_scenario(path)
    model = AttackModel(sc)
    packets = {j: Packet(0, j, [1.0, 2.0], [0.5]) for j in sc.agent_ids}

    def changed(k: int) -> dict[int, list]:
        """Every receiver's changed packets at step k (as a driver does: all, each step)."""
        d = model.decide(k)
        live = {j: Packet(k, j, p.x_hat, p.u_prev) for j, p in packets.items()}
        return {r: list(d.deception.apply(r, live)[1]) for r in range(1, 7)}

    assert [t.delivered.x_hat for t in changed(0)[4]] == [[1.0, 2.0], [1.0, 2.0]]  # + 0
    model.apply(TuneModel("push", {"value[0]": 0.5}))  # "inject +0.5 on agent 4 now"
    assert [t.delivered.x_hat for t in changed(1)[4]] == [[1.5, 2.0], [1.5, 2.0]]
    model.apply(SwitchModel("push", False, 4))
    assert all(v == [] for k in (2, 3, 4) for v in changed(k).values())
    got = changed(5)
    assert [(t.sender, t.source, t.delivered.step) for t in got[3]] == [(2, 0, 5)]
    assert sum(map(len, got.values())) == 1
    model.apply(SwitchModel("replay[0]", False))
    assert changed(6)[3] == []
    model.apply(SwitchModel("replay[0]", True))
    assert [t.source for t in changed(7)[3]] == [2]  # (7 - 5) mod 3: still in order
    with pytest.raises(CommandError, match=r"value\[7\]: no such component"):
        model.apply(TuneModel("push", {"value[7]": 1.0}))
    with pytest.raises(CommandError, match=r"target: attack push does not reach agent 2"):
        model.apply(SwitchModel("push", True, 2))
    with pytest.raises(CommandError, match=r"not a fault model.*push, replay\[0\]"):
        model.apply(SwitchModel("nope", True))


def test_scale_is_exact_and_noise_has_the_given_variances(tmp_path):
    path = scenario(tmp_path, """
[[attack.inject]]
scope = "link"
links = [[2, 1]]
mode = "scale"
value = [1.5, -0.5]
[[attack.inject]]
targets = [5]
mode = "noise"
value = [0.04, 0.25]
""")  # fmt: skip
    # 200 steps: inside the float64 horizon of this unstable A (step 239), where a difference
    # of two absolute estimates still resolves the noise
    sc = load_scenario(path).with_overrides(steps=200)
    record_run(sc, tmp_path / "sim.mcap")
    msgs = read_mcap(tmp_path / "sim.mcap")
    scaled = [t for t in inbox_truth(msgs, 1) if t["sender"] == 2]
    assert len(scaled) == 200
    for t in scaled:
        a, b = t["sent"]["x_hat"]
        assert t["delivered"]["x_hat"] == [a * 1.5, b * -0.5]
    noise = np.array([np.subtract(t["delivered"]["x_hat"], t["sent"]["x_hat"])
                      for t in inbox_truth(msgs, 5)])  # fmt: skip
    assert noise.shape == (200, 2)
    # sample variance of 200 normals: relative standard error sqrt(2/199) = 0.1
    np.testing.assert_allclose(noise.var(axis=0, ddof=1), [0.04, 0.25], rtol=0.35)
    assert abs(np.corrcoef(noise.T)[0, 1]) < 0.2
