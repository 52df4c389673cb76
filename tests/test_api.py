"""The Python API: the same numbers as the commands, scenarios from arrays and back to TOML."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from importlib.metadata import version

import numpy as np
import pytest

import testudo
from testudo.frontend import cli
from testudo.frontend.commands.help import reflow
from testudo.model.messages import json_text
from testudo.model.scenario import parse_scenario

SHIPPED = testudo.shipped_scenarios()
TIMING = ("elapsed_s", "agent_steps_per_s")  # wall-clock figures: differ between two runs


def _cli_json(capsys, *argv: str) -> dict:
    capsys.readouterr()
    assert cli.main(list(argv)) == 0
    return json.loads(capsys.readouterr().out)


def _as_json(result) -> dict:
    return json.loads(json_text(result.to_dict()))  # NaN -> null, as the command prints


def _arrays_of(sc: testudo.Scenario) -> dict:
    """A scenario's model as arrays, its other tables as the file's dictionaries."""
    d, raw = sc.dynamics, tomllib.loads(sc.text)
    followers = sc.agents[1:]
    return dict(
        A=d.A, B=d.B, C=d.C, Q=d.Q, R=d.R, P0=d.P0, input_delay=d.h1, output_delay=d.h2,
        leader_x0=sc.agents[0].x0, leader_input=sc.leader_input,
        follower_x0=np.stack([a.x0 for a in followers]),
        gains=np.stack([a.gain for a in followers]),
        offsets=np.stack([a.offset for a in followers]),
        edges=[(e.sender, e.receiver, e.weight) for e in sc.edges],
        steps=sc.run.steps, dt=sc.run.dt, seed=sc.run.seed, name=sc.name,
        description=sc.description or None, attack=raw.get("attack"),
        protocol=raw.get("protocol"), view=raw.get("view"),
    )  # fmt: skip


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_from_arrays_equals_the_loaded_file(path):
    sc = testudo.load_scenario(path)
    built = testudo.Scenario.from_arrays(**_arrays_of(sc), path=path)  # path: its controller
    assert built.equals(sc)
    assert not built.equals(sc.replace(run={"seed": sc.run.seed + 1}))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_to_toml_round_trips_every_shipped_scenario(path):
    sc = testudo.load_scenario(path)
    assert parse_scenario(sc.to_toml(), str(path)).equals(sc)
    longer = sc.with_overrides(steps=17, seed=5)
    back = parse_scenario(longer.to_toml(), str(path))
    assert back.equals(longer) and (back.run.steps, back.run.seed) == (17, 5)
    assert not back.equals(sc)


def test_replace_changes_one_key_and_validates_like_a_file():
    sc = testudo.load_scenario("paper-example-1")
    four = sc.replace(attack={"max_burst": 4})
    assert (four.attack.max_burst, four.attack.probability) == (4, sc.attack.probability)
    assert not four.equals(sc) and four.replace(attack={"max_burst": 2}).equals(sc)
    with pytest.raises(testudo.ScenarioError, match=r"\(replaced\): attack.maxburst: unknown key"):
        sc.replace(attack={"maxburst": 4})
    with pytest.raises(testudo.ScenarioError, match=r"dynamics.A: must be square, got 2x1"):
        sc.replace(dynamics={"A": [[1.0], [2.0]]})


def test_from_arrays_errors_name_the_key():
    base = _arrays_of(testudo.load_scenario("formation-wedge"))
    with pytest.raises(testudo.ScenarioError, match=r"^<from_arrays>: dynamics.A: is singular"):
        testudo.Scenario.from_arrays(**{**base, "A": np.zeros_like(base["A"])})


@pytest.mark.slow
def test_check_and_design_are_what_the_commands_print(capsys):
    report = testudo.check("paper-example-1")
    assert _as_json(report) == _cli_json(capsys, "check", "paper-example-1", "--json")
    assert report.schur is False and report.theorem.B_bar.shape == (2, 1)
    design = testudo.design("paper-example-1")
    assert _as_json(design) == _cli_json(capsys, "design", "paper-example-1", "--json")
    assert design.ok and design.gains.shape == (6, 1, 2)
    assert np.all(design.gains == design.gains[0])  # one common gain
    assert design.to_pandas().shape == (12, 4)


def test_simulate_is_what_the_command_prints(capsys):
    sim = testudo.simulate("formation-wedge", runs=4, steps=60, seed=3)
    printed = _cli_json(capsys, "simulate", "formation-wedge", "--runs", "4", "--steps", "60",
                        "--seed", "3", "--json")  # fmt: skip
    mine = _as_json(sim)
    for key in TIMING:
        mine.pop(key), printed.pop(key)
    assert mine == printed
    assert sim.ms.shape == (4, 60) and sim.attack_share.shape == (4,)
    assert sim.figures["ms_consensus_error"] == pytest.approx(sim.ms.mean(axis=0).tolist())
    frame = sim.to_pandas()
    assert frame.shape == (240, 3) and frame["ms_consensus_error"].iloc[61] == sim.ms[1, 1]


def test_simulate_chooses_the_engine_and_frame():
    unstable = testudo.simulate("paper-example-1-designed", runs=2, steps=30)
    assert (unstable.figures["engine"], unstable.figures["frame"]) == ("batched", "leader")
    own = testudo.simulate("wedge-controller-paper", runs=1, steps=10)
    assert (own.figures["engine"], own.figures["frame"]) == ("reference", "absolute")
    with pytest.raises(testudo.ArgumentError, match=r"^runs: must be at least 1, got 0$"):
        testudo.simulate("formation-wedge", runs=0)


@pytest.mark.slow
def test_sweep_is_what_the_command_prints(capsys):
    res = testudo.sweep("formation-wedge", alpha=[0.0, 0.5], max_burst=[1, 3], runs=3,
                        steps=40, modes=["predict", "hold"])  # fmt: skip
    printed = _cli_json(capsys, "sweep", "formation-wedge", "--alpha", "0,0.5", "--max-burst",
                        "1,3", "--runs", "3", "--steps", "40", "--modes", "predict,hold",
                        "--json")  # fmt: skip
    assert _as_json(res) == printed
    assert res.noise_floor["hold"].shape == (2, 2)
    assert res.noise_floor["hold"][1, 0] == printed["modes"]["hold"]["noise_floor"][1][0]
    assert len(res.to_pandas()) == 8


def test_read_run_and_analyze_are_what_the_command_prints(tmp_path, capsys):
    path = tmp_path / "run.mcap"
    testudo.simulate("formation-wedge", steps=30, record=path)
    run = testudo.read_run(path)
    assert run.z.shape == (30, len(run.scenario.agents), run.scenario.dynamics.n)
    analysis = testudo.analyze(path)
    assert _as_json(analysis) == _cli_json(capsys, "analyze", str(path), "--json")
    assert analysis.ms.shape == (30,) and len(analysis.to_pandas()) == 30
    frame = run.to_pandas()  # tidy: one row per step and agent, as states.csv
    agents, n = len(run.scenario.agents), run.scenario.dynamics.n
    assert len(frame) == 30 * agents
    row = frame[(frame.step == 17) & (frame.agent == 2)].iloc[0]
    assert [row[f"z{c}"] for c in range(n)] == list(run.z[17, 2])
    assert row["attacked"] == int(run.attacked[17, 2]) and row["t"] == run.t[17]


def test_to_pandas_says_what_is_missing(monkeypatch):
    sim = testudo.simulate("formation-wedge", steps=10)
    monkeypatch.setitem(sys.modules, "pandas", None)  # as if not installed
    with pytest.raises(ModuleNotFoundError, match=r"pip install 'testudo\[pandas\]'"):
        sim.to_pandas()


def test_the_public_names():
    for name in testudo.__all__:
        assert getattr(testudo, name) is not None, name
    assert testudo.simulate is testudo.api.simulate
    with pytest.raises(AttributeError, match="no attribute 'simulator'"):
        _ = testudo.simulator


@pytest.mark.process
def test_importing_testudo_loads_no_heavy_package():
    code = (
        "import sys, testudo; "
        "print(','.join(m for m in ('zenoh', 'scipy', 'viser', 'filterpy', 'matplotlib') "
        "if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True,
                         check=True)  # fmt: skip
    assert out.stdout.strip() == ""


def test_version_is_the_packages(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out == f"testudo {version('testudo')}\n"
    assert testudo.__version__ == version("testudo")


@pytest.mark.parametrize("name", list(cli.COMMANDS))
def test_help_names_optional_values_plainly(name, capsys):
    with pytest.raises(SystemExit):
        cli.main([name, "--help"])
    assert "{None}" not in capsys.readouterr().out


def test_help_joins_an_arguments_wrapped_lines():
    doc = """Summary.

    More.

    Args:
        runs: Monte Carlo runs, independent
            draws.
        seed: the seed.
    """
    assert reflow(doc).splitlines()[-3:] == [
        "Args:",
        "    runs: Monte Carlo runs, independent draws.",
        "    seed: the seed.",
    ]


def test_user_commands_come_before_the_roles():
    names = list(cli.COMMANDS)
    assert names[-len(cli.ROLES) :] == list(cli.ROLES)
