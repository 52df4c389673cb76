"""Every fault model over Zenoh: `testudo run` equals `simulate --record`, records included."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_runtime import ROOT, assert_same_states, finish, launch, read_mcap, states

from testudo.network.simulated import record_run
from testudo.scenario import load_scenario

pytestmark = pytest.mark.zenoh
EX1 = ROOT / "scenarios" / "paper-example-1.toml"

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
}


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
     ("combined", True)],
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
