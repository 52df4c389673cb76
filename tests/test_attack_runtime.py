"""Every fault model over Zenoh: `testudo run` equals `simulate --record`, records included."""

from __future__ import annotations

import queue
import subprocess
from pathlib import Path

import pytest
from conftest import ROOT
from test_runtime import assert_same_states, cli, finish, launch, read_mcap, states
from test_runtime_control import Watch

from testudo.logformat import names
from testudo.model.scenario import load_scenario
from testudo.network.session import free_port, reliable_publisher
from testudo.network.simulated import record_run

pytestmark = pytest.mark.zenoh
EX1 = ROOT / "scenarios" / "paper-example-1.toml"
LAND_STEPS, LAND_S = 5, 5.0  # a command lands within a few hand-made steps, each waited LAND_S

MODELS = {
    "markov": """
[[attack.markov]]
mean_loss = 0.3
mean_burst = 3
targets = [1, 2, 4]
""",
    "budget-link": """
[[attack.budget]]
scope = "link"
links = [[2, 1], [1, 2], [4, 5]]
kappa = 2
T = 3.0
eta = 1
tau_D = 8.0
strategy = "random"
probability = 0.7
""",
    "delay": """
[[attack.delay]]
max_steps = 3
distribution = "uniform"
targets = [1, 2, 5]
""",
    "combined": """
[[attack.markov]]
p = 0.1
r = 0.5
loss_good = 0.05
start = 5
stop = 40
[[attack.budget]]
kappa = 1
T = 5.0
targets = [3]
[[attack.delay]]
max_steps = 4
distribution = "geometric"
mean = 1.5
""",
    "deception": """
[[attack.inject]]
targets = [2]
start = 5
stop = 30
value = [0.5, -0.25]
[[attack.inject]]
senders = [4]
mode = "noise"
value = [0.01, 0.02]
probability = 0.5
[[attack.inject]]
scope = "link"
links = [[2, 1]]
mode = "scale"
value = [1.1, 0.9]
start = 10
[[attack.replay]]
senders = [5]
capture = [3, 8]
start = 20
stop = 45
[[attack.delay]]
steps = 1
targets = [6]
""",
}
# the detector on top of the deception attacks (tests/test_detector.py scores it)
MODELS["detector"] = MODELS["deception"] + '[protocol]\ndetector = "chi2"\nfalse_alarm = 0.05\n'


def scenario_with(tmp_path: Path, name: str) -> Path:
    text = EX1.read_text().replace("probability = 0.6", "probability = 0.2") + MODELS[name]
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def by_step(msgs, key) -> list[dict]:
    return sorted(msgs[key], key=lambda m: m["step"])


@pytest.mark.parametrize(
    ("name", "packed"),
    [("markov", False), ("budget-link", False), ("delay", True), ("combined", False),
     ("combined", True), ("deception", False), ("deception", True),
     ("detector", False), ("detector", True)],
)  # fmt: skip
def test_run_equals_simulate_for_each_model(tmp_path, name, packed):
    T = 50
    path = scenario_with(tmp_path, name)
    extra = ["--agents-per-process", "3"] if packed else []
    proc = launch(path, tmp_path / "run", f"m{len(name)}{int(packed)}", "--steps", str(T), *extra)
    out = finish(proc, timeout=120)
    assert proc.returncode == 0, out
    got = read_mcap(tmp_path / "run" / "run.mcap")
    record_run(load_scenario(path).with_overrides(steps=T), tmp_path / "sim.mcap")
    want = read_mcap(tmp_path / "sim.mcap")
    assert_same_states(states(got), states(want))
    assert by_step(got, ("proxy", "step")) == by_step(want, ("proxy", "step"))
    for r in range(1, 6):
        key = ("agent", str(r), "inbox")
        assert by_step(got, key) == by_step(want, key), key
    steps = by_step(want, ("proxy", "step"))
    sent = dropped = delivered = 0
    for s in steps:  # sent = dropped + delivered + in flight, at every step
        sent, dropped, delivered = (
            sent + s["sent"],
            dropped + s["dropped"],
            delivered + s["delivered"],
        )
        assert sent == dropped + delivered + s.get("in_flight", 0), s
    assert dropped > 0, "the model attacked nothing: the comparison would be weak"
    if "delay" in MODELS[name]:
        assert sum(s.get("delayed", 0) for s in steps) > 0
    if name == "detector":  # every verdict, the same on both records
        for r in range(1, 7):
            key = ("agent", str(r), "state")
            verdicts = [m.get("verdicts", []) for m in by_step(got, key)]
            assert verdicts == [m.get("verdicts", []) for m in by_step(want, key)]
            assert sum(map(len, verdicts)) >= 25
    if name in ("deception", "detector"):  # the ground truth of every changed packet
        truth = [m.get("deceived", []) for r in range(1, 7) for m in got[("agent", str(r),
                 "inbox")]]  # fmt: skip
        assert sum(map(len, truth)) > 50


def attack_cli(port: int, rid: str, w: Watch, *flags: str) -> dict:
    """`testudo attack FLAGS` on the run's hub; the proxy's applied record that answers it."""
    sent = subprocess.run(
        cli("attack", "--connect", f"tcp/127.0.0.1:{port}", "--run-id", rid, *flags),
        cwd=ROOT, capture_output=True, timeout=60,
    )  # fmt: skip
    assert sent.returncode == 0, sent.stderr.decode()
    return w.until(names.applied(rid, "proxy"), lambda m: True)


def test_models_switch_and_retune_live_and_every_command_is_recorded(tmp_path):
    """The clock is paused at step 3 and stepped by hand: every command lands at a step the
    test chose (the proxy applies a command as it decides the next step), not at one the wall
    clock chose."""
    path = scenario_with(tmp_path, "combined")
    port, rid = free_port(), "livemodel"
    proc = launch(path, tmp_path / "run", rid, "--steps", "300", "--pace", "10",
                  "--port", str(port))  # fmt: skip
    step_key, applied = names.proxy_step(rid), names.applied(rid, "proxy")
    clock_applied = names.applied(rid, "clock")
    w = Watch(port, rid, [step_key, applied, clock_applied])
    budget_hit = False

    def until_step(k: int) -> None:
        """Take the proxy's step records up to step k, noting any hit of budget[0]."""

        def taken(m: dict) -> bool:
            nonlocal budget_hit
            budget_hit |= "budget[0]" in m.get("hits", {})
            return m["step"] >= k

        if w.last.get(step_key, {"step": -1})["step"] < k:
            w.until(step_key, taken)

    def step_once() -> int:
        """One step of the paused clock; the step it allowed, once the proxy has done it."""
        clock.put(b'{"op":"step"}')
        k = w.until(clock_applied, lambda m: True)["step"]
        until_step(k)
        return k

    def landed() -> dict:
        """Steps until the proxy's applied record comes: a command that reaches the proxy after
        the next step's packets (the hub gives no order between two keys) lands a step later."""
        for _ in range(LAND_STEPS):
            step_once()
            try:
                return w.until(applied, lambda m: True, timeout=LAND_S)
            except queue.Empty:
                continue
        raise AssertionError(f"no applied record within {LAND_STEPS} steps")

    def send(*flags: str) -> dict:
        """`testudo attack FLAGS`, then steps until the proxy's applied record answers it."""
        sent = subprocess.run(
            cli("attack", "--connect", f"tcp/127.0.0.1:{port}", "--run-id", rid, *flags),
            cwd=ROOT, capture_output=True, timeout=60,
        )  # fmt: skip
        assert sent.returncode == 0, sent.stderr.decode()
        return landed()

    try:
        until_step(3)
        clock = reliable_publisher(w.session, names.clock_control(rid))
        clock.put(b'{"op":"pause"}')
        until_step(w.until(clock_applied, lambda m: True)["step"])
        # straight onto the control key: the change must land well before the model's stop
        pub = reliable_publisher(w.session, names.attack_control(rid))
        pub.put(b'{"op":"tune","model":"markov[0]","values":{"p":1,"r":0}}')
        tuned = landed()
        k = w.last[step_key]["step"]
        assert tuned["command"]["values"] == {"p": 1.0, "r": 0.0}
        while not budget_hit:  # one step at a time, until budget[0] has hit once
            assert k < 35, "budget[0] never hit"
            k = step_once()
        off = send("--model", "budget[0]", "--off", "--target", "3")
        assert off["command"] == {"op": "model", "model": "budget[0]", "on": False, "target": 3}
        bad = send("--model", "markov[0]", "--set", "p=2")
        assert "p" in bad["error"] and "less than or equal to 1" in bad["error"]
        clock.put(b'{"op":"pace","hz":0}')
        clock.put(b'{"op":"resume"}')
        until_step(299)
    except BaseException:
        proc.terminate()
        raise
    finally:
        w.close()
    out = finish(proc)
    assert proc.returncode == 0, out
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    recorded = msgs[("proxy", "applied")]
    assert [m.get("error") is None for m in recorded] == [True, True, False]
    k_tune, k_off = recorded[0]["step"], recorded[1]["step"]
    steps = {m["step"]: m for m in msgs[("proxy", "step")]}
    assert any("budget[0]" in steps[k].get("hits", {}) for k in range(k_off))
    assert all("budget[0]" not in steps[k].get("hits", {}) for k in range(k_off, 300))
    # p = 1, r = 0: from the step after the change every target is in the bad state for good
    # (within the model's window [5, 40))
    assert k_tune + 1 < 40
    n = load_scenario(path).n_followers
    assert all(len(steps[k]["hits"]["markov[0]"]) == n for k in range(max(k_tune + 1, 5), 40))
    assert all("markov[0]" not in steps[k].get("hits", {}) for k in range(40, 300))


def test_deceptions_start_stop_and_retune_live_and_are_recorded(tmp_path):
    path = tmp_path / "live-deception.toml"
    path.write_text(EX1.read_text().replace("probability = 0.6", "probability = 0.0") + """
[[attack.inject]]
targets = [4]
value = [0.0, 0.0]
[[attack.replay]]
senders = [2]
targets = [3]
capture = [0, 4]
start = 5
""")  # fmt: skip
    port, rid = free_port(), "livedec"
    proc = launch(path, tmp_path / "run", rid, "--steps", "200", "--pace", "10",
                  "--port", str(port))  # fmt: skip
    step_key, applied = names.proxy_step(rid), names.applied(rid, "proxy")
    w = Watch(port, rid, [step_key, applied])

    def send(*flags: str) -> dict:
        return attack_cli(port, rid, w, *flags)

    try:
        w.until(step_key, lambda m: m["step"] >= 8)
        tuned = send("--model", "inject[0]", "--set", "value[0]=0.5")  # +0.5 on agent 4 now
        assert tuned["command"] == {"op": "tune", "model": "inject[0]",
                                    "values": {"value[0]": 0.5}}  # fmt: skip
        off = send("--model", "replay[0]", "--off")
        assert off.get("error") is None
        bad = send("--model", "inject[0]", "--set", "value[5]=1")
        assert "value[5]: no such component" in bad["error"]
        w.until(step_key, lambda m: m["step"] == 199, timeout=120)
    except BaseException:
        proc.terminate()
        raise
    finally:
        w.close()
    out = finish(proc)
    assert proc.returncode == 0, out
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    recorded = msgs[("proxy", "applied")]
    assert [m.get("error") is None for m in recorded] == [True, True, False]
    k_tune, k_off = recorded[0]["step"], recorded[1]["step"]
    assert 8 <= k_tune < k_off < 199
    for m in msgs[("agent", "4", "inbox")]:  # agent 4 hears 0 and 5: both packets changed
        truth = m["deceived"]
        assert len(truth) == 2
        added = 0.5 if m["step"] >= k_tune else 0.0
        for t in truth:
            want = [t["sent"]["x_hat"][0] + added, t["sent"]["x_hat"][1]]
            assert t["delivered"]["x_hat"] == want, (m["step"], k_tune)
    replayed = {m["step"] for m in msgs[("agent", "3", "inbox")] if m.get("deceived")}
    assert replayed == set(range(5, k_off))
