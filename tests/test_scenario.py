"""Scenario loading: the shipped files load, and every kind of bad file gets one clear line."""

from __future__ import annotations

import numpy as np
import pytest

from testudo.frontend.cli import main
from testudo.model.scenario import ScenarioError, load_scenario, parse_scenario

GOOD = """
[run]
steps = 50
dt = 0.1
seed = 1

[dynamics]
A = [[1.2, 0.25], [-0.2, 1.0]]
B = [[0.0], [1.0]]
C = [[1.0, 0.0]]
input_delay = 2
output_delay = 1
Q = [[1e-3, 0.0], [0.0, 1e-3]]
R = [[2e-3]]

[leader]
x0 = [1.0, 5.0]
input = 0.8

[[followers]]
x0 = [1.5, 1.0]
gain = [[-0.2, 0.4]]

[[followers]]
x0 = [2.5, 2.0]
gain = [[-0.3, 0.04]]

[topology]
edges = [[0, 1], [1, 2, 0.5]]
"""


def test_every_shipped_scenario_loads(scenario_dir) -> None:
    files = sorted(scenario_dir.glob("*.toml"))
    assert len(files) >= 3
    for f in files:
        sc = load_scenario(f)
        assert sc.n_followers >= 1, f


def test_good_file_gives_frozen_read_only_model() -> None:
    sc = parse_scenario(GOOD, "good.toml")
    assert sc.leader_input.tolist() == [0.8]  # a scalar is fine when m = 1
    assert sc.dynamics.P0.tolist() == (1e-3 * np.eye(2)).tolist()  # default P0
    assert sc.adjacency.tolist() == [[0.0, 0.0], [0.5, 0.0]]
    assert sc.leader_weights.tolist() == [1.0, 0.0]
    with pytest.raises(ValueError, match="read-only"):
        sc.dynamics.A[0, 0] = 5.0
    with pytest.raises(AttributeError):
        sc.compensation = "none"  # type: ignore[misc]


def _sub(old: str, new: str) -> str:
    assert old in GOOD, old
    return GOOD.replace(old, new, 1)


BAD = [
    (
        _sub("A = [[1.2, 0.25], [-0.2, 1.0]]", "A = [[1.2, 0.25, 1.0], [-0.2, 1.0, 0.0]]"),
        r"dynamics\.A: must be square, got 2x3",
    ),
    (_sub("B = [[0.0], [1.0]]", "B = [[0.0]]"), r"dynamics\.B: expected a 2x1 matrix, got 1x1"),
    (
        _sub("C = [[1.0, 0.0]]", "C = [[1.0, 0.0, 2.0]]"),
        r"dynamics\.C: expected a 1x2 matrix, got 1x3",
    ),
    (
        _sub("A = [[1.2, 0.25], [-0.2, 1.0]]", "A = [[1.0, 2.0], [2.0, 4.0]]"),
        r"dynamics\.A: is singular; the delay-free transformation",
    ),
    (_sub("input_delay = 2", "input_delay = -1"), r"dynamics\.input_delay: must be >= 0, got -1"),
    (
        _sub("output_delay = 1", "output_delay = -3"),
        r"dynamics\.output_delay: must be >= 0, got -3",
    ),
    (
        _sub("Q = [[1e-3, 0.0], [0.0, 1e-3]]", "Q = [[1e-3, 1.0], [0.0, 1e-3]]"),
        r"dynamics\.Q: must be symmetric",
    ),
    (
        _sub("Q = [[1e-3, 0.0], [0.0, 1e-3]]", "Q = [[1e-3, 0.0], [0.0, -1e-3]]"),
        r"dynamics\.Q: must be positive semidefinite",
    ),
    (_sub("R = [[2e-3]]", "R = [[0.0]]"), r"dynamics\.R: must be positive definite"),
    (
        _sub("R = [[2e-3]]", "R = [[2e-3]]\nP0 = [[1.0, 2.0], [2.0, 1.0]]"),
        r"dynamics\.P0: must be positive semidefinite",
    ),
    (
        _sub("edges = [[0, 1], [1, 2, 0.5]]", "edges = [[0, 1], [1, 7]]"),
        r"topology\.edges\[1\]: names agent 7, but the agents are 0\.\.2",
    ),
    (
        _sub("edges = [[0, 1], [1, 2, 0.5]]", "edges = [[0, 1], [2, 2]]"),
        r"topology\.edges\[1\]: self loop on agent 2",
    ),
    (
        _sub("edges = [[0, 1], [1, 2, 0.5]]", "edges = [[0, 1], [2, 1]]"),
        r"topology\.edges: no path from the leader reaches follower\(s\) \[2\]",
    ),
    (
        _sub("edges = [[0, 1], [1, 2, 0.5]]", "edges = [[0, 1], [1, 0]]"),
        r"topology\.edges\[1\]: the leader \(agent 0\) receives nothing",
    ),
    (
        _sub("edges = [[0, 1], [1, 2, 0.5]]", "edges = [[0, 1], [1, 2, -1.0]]"),
        r"topology\.edges\[1\]: weight must be positive",
    ),
    (
        _sub("gain = [[-0.3, 0.04]]", "gain = [[-0.3, 0.04]]\noffset = [1.0, 0.0]"),
        r"followers\[1\]\.offset: infeasible formation offset",
    ),
    (
        _sub("gain = [[-0.2, 0.4]]", "gain = [[-0.2, 0.4, 1.0]]"),
        r"followers\[0\]\.gain: expected a 1x2 matrix, got 1x3",
    ),
    (_sub("x0 = [1.5, 1.0]", "x0 = [1.5]"), r"followers\[0\]\.x0: expected 2 numbers, got 1"),
    (_sub("seed = 1", "seed = 1\nspeed = 3"), r"run\.speed: unknown key"),
    (_sub("[leader]", "[extras]\nfoo = 1\n[leader]"), r"extras: unknown key"),
    (_sub("steps = 50", 'steps = "many"'), r"run\.steps: Input should be a valid integer"),
    (GOOD + "[attack]\nprobability = 1.5\n", r"attack\.probability: Input should be less than"),
    (
        GOOD + "[attack]\nwindows = [{ agents = [0], start = 1, stop = 3 }]\n",
        r"attack\.windows\[0\]\.agents: 0 is not a follower id",
    ),
    (GOOD + "[view]\nposition = [0, 0]\n", r"view\.position: expected two distinct state indices"),
    (
        GOOD + '[view]\nstate_names = ["speed"]\n',
        r"view\.state_names: expected 2 names \(one per state\), got 1",
    ),
    (
        GOOD + '[view]\nstate_names = ["v", 3]\n',
        r"view\.state_names\.1: Input should be a valid str",
    ),
    (GOOD + '[view]\nstate_names = ["v", "v"]\n', r"view\.state_names: names must be non-empty"),
    (GOOD + '[view]\nstate_names = "speed"\n', r"view\.state_names: Input should be a valid list"),
    (
        GOOD + '[protocol]\ncompensation = "guess"\n',
        r"protocol\.compensation: Input should be one of 'hold', 'none', 'predict', got 'guess'$",
    ),
    (
        _sub("steps = 50", "steps = true"),
        r"run\.steps: Input should be a valid integer, got a bool",
    ),
    (_sub("steps = 50", "steps = 0"), r"run\.steps: Input should be greater than or equal to 1$"),
    (_sub("dt = 0.1", "dt = 0"), r"run\.dt: Input should be greater than 0$"),
    (_sub("seed = 1", "seed = 1\n[runs]"), r"runs: unknown key"),
    (_sub("gain = [[-0.2, 0.4]]\n", ""), r"followers\.0\.gain: required key missing$"),
    (GOOD.split("[[followers]]")[0] + "[topology]\nedges = []\n", r"followers: required key"),
    (
        GOOD + "[attack]\nwindows = 3\n",
        r"attack\.windows: Input should be a valid list, got an int",
    ),
    (
        GOOD + "[[attack.budget]]\nkappa = 1\nT = 2\nstrategy = 'lazy'\n",
        r"attack\.budget\.0\.strategy: Input should be one of 'greedy', 'random', got 'lazy'$",
    ),
    (
        GOOD + "[[attack.replay]]\nsenders = []\ncapture = [0, 2]\nstart = 3\n",
        r"attack\.replay\.0\.senders: List should have at least 1 item$",
    ),
    ("this is = not [toml", r"not valid TOML"),
]


@pytest.mark.parametrize(("text", "match"), BAD, ids=[m for _, m in BAD])
def test_bad_scenarios_name_the_file_and_the_key(text: str, match: str) -> None:
    with pytest.raises(ScenarioError, match=r"^bad\.toml: " + match) as info:
        parse_scenario(text, "bad.toml")
    assert "\n" not in str(info.value)


def test_zero_delays_are_fine() -> None:
    sc = parse_scenario(
        _sub("input_delay = 2", "input_delay = 0").replace("output_delay = 1", "output_delay = 0"),
        "z.toml",
    )
    assert (sc.dynamics.h1, sc.dynamics.h2) == (0, 0)


def test_cli_prints_one_line_and_exits_2(tmp_path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(_sub("input_delay = 2", "input_delay = -1"))
    assert main(["simulate", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"testudo: error: {bad}: dynamics.input_delay: must be >= 0, got -1"
    assert main(["simulate", str(tmp_path / "missing.toml")]) == 2
    assert "no such scenario file" in capsys.readouterr().err


def test_state_names_name_the_components() -> None:
    named = parse_scenario(
        GOOD + '[view]\nspeed_heading = [0, 1]\nstate_names = ["speed", "heading"]\n'
    )
    assert named.state_labels == ("speed", "heading")
    assert named.view is not None and named.view.kind == "speed_heading"
    alone = parse_scenario(GOOD + '[view]\nstate_names = [" v ", "theta"]\n')
    assert alone.state_labels == ("v", "theta") and alone.view is None
    assert parse_scenario(GOOD).state_labels == ("x[0]", "x[1]")
