"""`testudo simulate` and `testudo sweep`: the noise floor against an independent Monte Carlo
written here from the paper, seeds, JSON keys, the sweep grid and its figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from testudo.analysis.reader import read_run
from testudo.frontend.cli import main
from testudo.frontend.commands.simulate import simulate
from testudo.frontend.commands.sweep import parse_alpha, parse_bursts, sweep
from testudo.frontend.errors import UsageError
from testudo.model.scenario import load_scenario

# Planar-ish double integrators (position, velocity) holding offsets along the position, with
# an input delay of 1 and an output delay of 2; no attack. rho(A_x) < 1 for this gain.
STABLE = """
name = "stable-line"
[run]
steps = 200
seed = 5

[dynamics]
A = [[1.0, 0.1], [0.0, 1.0]]
B = [[0.005], [0.1]]
C = [[1.0, 0.0]]
input_delay = 1
output_delay = 2
Q = [[1e-4, 0.0], [0.0, 1e-3]]
R = [[1e-2]]
P0 = [[1e-2, 0.0], [0.0, 1e-2]]

[leader]
x0 = [0.0, 0.5]
input = [0.0]

{followers}

[topology]
edges = [[0, 1], [0, 4], [1, 2], [2, 3], [4, 5], [5, 6], [2, 1, 0.5], [5, 4]]
"""


def _followers() -> str:
    out = []
    for i in range(1, 7):
        gain = [[1.5 + 0.1 * i, 2.5]]
        out.append(
            f"[[followers]]\nx0 = [{0.2 * i}, 0.0]\ngain = {gain}\noffset = [{-1.0 * i}, 0.0]"
        )
    return "\n".join(out)


@pytest.fixture
def stable_path(tmp_path: Path) -> Path:
    p = tmp_path / "stable.toml"
    p.write_text(STABLE.format(followers=_followers()))
    return p


def independent_ms(path: Path, runs: int, seed: int) -> np.ndarray:
    """E||z_i(k) - z_0(k) - f_i||^2 per step by a Monte Carlo of (1), (3)-(4), (6), (9) with
    every packet delivered, written from the paper: full time histories, Laplacian form of (9),
    textbook Kalman update, its own random numbers. Only the file parsing is shared."""
    sc = load_scenario(path)
    d = sc.dynamics
    A, B, C, Q, Rm = (np.array(M) for M in (d.A, d.B, d.C, d.Q, d.R))
    h1, h2, T = d.h1, d.h2, sc.run.steps
    h = h1 + h2
    Ai = np.linalg.inv(A)
    Bb = np.linalg.matrix_power(Ai, h1) @ B
    Cb = C @ np.linalg.matrix_power(Ai, h2)
    N1 = len(sc.agents)
    n, m = A.shape[0], B.shape[1]
    W = np.zeros((N1, N1))  # W[i, j]: weight of i hearing j (the leader included)
    for e in sc.edges:
        W[e.receiver, e.sender] = e.weight
    Lap = np.diag(W.sum(axis=1)) - W
    G = np.zeros((N1, m, n))
    for a in sc.agents[1:]:
        G[a.id] = a.gain
    f = np.array([a.offset for a in sc.agents])
    u0 = np.array(sc.leader_input)
    rng = np.random.default_rng(seed)
    Lq, Lr = np.linalg.cholesky(Q), np.linalg.cholesky(Rm)

    X = np.zeros((T + 1, runs, N1, n))  # x(k)
    U = np.zeros((T, runs, N1, m))  # u(k)
    X[0] = np.array([a.x0 for a in sc.agents])
    xh = X[0].copy()
    P = np.array(d.P0)

    def past(k: int, count: int) -> np.ndarray:
        """sum_{j=k-count}^{k-1} A^(k-1-j) B_bar u(j), with u(j) = 0 for j < 0."""
        s = np.zeros((runs, N1, n))
        for j in range(max(0, k - count), k):
            s += U[j] @ (np.linalg.matrix_power(A, k - 1 - j) @ Bb).T
        return s

    ms = np.empty(T)
    for k in range(T):
        if k >= h2:
            y = X[k - h2] @ C.T + rng.standard_normal((runs, N1, C.shape[0])) @ Lr.T
            yt = y + past(k, h) @ Cb.T  # (4)
            S = Cb @ P @ Cb.T + Rm
            K = P @ Cb.T @ np.linalg.inv(S)
            xh = xh + (yt - xh @ Cb.T) @ K.T
            P = (np.eye(n) - K @ Cb) @ P
        z = X[k] + past(k, h1)  # (3)
        err = z[:, 1:] - z[:, :1] - f[1:]
        ms[k] = np.mean(np.sum(err**2, axis=-1))
        # (9): u_i = G_i sum_j w_ij ((x^_j - f_j) - (x^_i - f_i)) + u_0; the leader applies u_0.
        drive = -np.einsum("ij,rjn->rin", Lap, xh - f)
        U[k] = np.einsum("imn,rin->rim", G, drive) + u0
        U[k, :, 0] = u0
        applied = U[k - h1] if k - h1 >= 0 else np.zeros_like(U[k])
        X[k + 1] = X[k] @ A.T + applied @ B.T + rng.standard_normal((runs, N1, n)) @ Lq.T
        xh = xh @ A.T + U[k] @ Bb.T
        P = A @ P @ A.T + Q
    return ms


def run_json(capsys, *args: str) -> dict:
    assert main(["simulate", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_noise_floor_matches_an_independent_monte_carlo(stable_path, capsys):
    res = run_json(capsys, str(stable_path), "--runs", "1000")
    ref = independent_ms(stable_path, 1000, seed=2024)
    tail = len(ref) // 4
    ref_floor = float(np.mean(ref[-tail:]))
    assert not res["diverged"]
    assert res["noise_floor"] == pytest.approx(ref_floor, rel=0.10)
    # The transient agrees too (same initial conditions, no noise needed to explain it).
    assert res["ms_consensus_error"][0] == pytest.approx(ref[0], rel=1e-9)
    assert res["ms_consensus_error"][20] == pytest.approx(ref[20], rel=0.10)
    # The reported standard error is the spread of the run means: the floor is well resolved.
    assert 0 < res["noise_floor_std_error"] < 0.05 * res["noise_floor"]


def test_json_keys_and_seed(stable_path, capsys):
    a = run_json(capsys, str(stable_path), "--runs", "30", "--steps", "40", "--seed", "9")
    b = run_json(capsys, str(stable_path), "--runs", "30", "--steps", "40", "--seed", "9")
    assert a == {**b, "elapsed_s": a["elapsed_s"], "agent_steps_per_s": a["agent_steps_per_s"]}
    for key in (
        "ms_consensus_error",
        "ms_std_error",
        "noise_floor",
        "noise_floor_std_error",
        "diverged",
        "attack_rate_effective",
        "attack_rate_measured",
        "engine",
        "agent_steps_per_s",
    ):
        assert key in a
    assert len(a["ms_consensus_error"]) == 40 == len(a["ms_std_error"])
    assert a["engine"] == "batched" and a["seed"] == 9 and a["runs"] == 30
    c = run_json(capsys, str(stable_path), "--runs", "30", "--steps", "40", "--seed", "10")
    assert c["ms_consensus_error"][-1] != a["ms_consensus_error"][-1]


def test_batched_and_reference_engines_agree(scenario_dir, capsys):
    path = str(scenario_dir / "paper-example-1.toml")  # attacked, h1 = 2, h2 = 1
    ref = run_json(capsys, path, "--runs", "2", "--steps", "40", "--engine", "reference")
    bat = run_json(capsys, path, "--runs", "2", "--steps", "40")
    assert ref["engine"] == "reference" and bat["engine"] == "batched"
    np.testing.assert_allclose(bat["ms_consensus_error"], ref["ms_consensus_error"], rtol=1e-9)
    assert bat["attack_rate_measured"] == ref["attack_rate_measured"]


def test_printed_example_diverges(scenario_dir, capsys):
    res = run_json(capsys, str(scenario_dir / "paper-example-1.toml"), "--runs", "20")
    assert res["diverged"]


def test_simulate_flag_errors(stable_path):
    with pytest.raises(UsageError, match="--runs: must be at least 1"):
        simulate(stable_path, runs=0)
    with pytest.raises(UsageError, match="--record: needs --runs 1"):
        simulate(stable_path, runs=2, record=Path("x.mcap"))
    with pytest.raises(UsageError, match="--fast-draws: only the batched engine"):
        simulate(stable_path, fast_draws=True, engine="reference")


def test_text_output(stable_path, capsys):
    assert main(["simulate", str(stable_path), "--runs", "5", "--steps", "40"]) == 0
    out = capsys.readouterr().out
    assert "noise floor" in out and "batched engine" in out


# ---------------------------------------------------------------------------------------------


def test_grid_parsing():
    assert parse_alpha("0:0.9:10") == pytest.approx([0.1 * i for i in range(10)])
    assert parse_alpha("0.2,0.5") == [0.2, 0.5]
    assert parse_bursts("1,2,4,8") == [1, 2, 4, 8]
    with pytest.raises(UsageError, match="--alpha: expected START:STOP:COUNT"):
        parse_alpha("0:1")
    with pytest.raises(UsageError, match=r"--alpha: probabilities must lie in \[0, 1\]"):
        parse_alpha("0:1.5:3")
    with pytest.raises(UsageError, match="--max-burst: expected a comma list"):
        parse_bursts("1,two")
    with pytest.raises(UsageError, match="--max-burst: must be >= 0"):
        parse_bursts("-1")


def sweep_json(capsys, *args: str) -> dict:
    assert main(["sweep", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_sweep_grid_and_heatmaps(stable_path, tmp_path, capsys):
    res = sweep_json(
        capsys,
        str(stable_path),
        *("--alpha", "0,0.6", "--max-burst", "1,3", "--runs", "40", "--steps", "60"),
        *("--plots", str(tmp_path / "figs")),
    )
    assert set(res["modes"]) == {"predict", "hold", "none"}
    assert res["alpha"] == [0.0, 0.6] and res["max_burst"] == [1, 3]
    floors = {m: np.array(g["noise_floor"]) for m, g in res["modes"].items()}
    # alpha = 0: no attack, so neither d nor the mode matters; the draws are common: equal.
    zero = floors["predict"][0, 0]
    for f in floors.values():
        assert f[0, 0] == zero and f[0, 1] == zero
    # An attacked cell equals `simulate` on a file with the same settings.
    text = stable_path.read_text() + "\n[attack]\nprobability = 0.6\nmax_burst = 3\n"
    attacked = tmp_path / "attacked.toml"
    attacked.write_text(text.replace("[topology]", '[protocol]\ncompensation = "hold"\n[topology]'))
    sim = run_json(capsys, str(attacked), "--runs", "40", "--steps", "60")
    assert floors["hold"][1, 1] == pytest.approx(sim["noise_floor"], rel=1e-12)
    assert floors["hold"][1, 1] > zero
    for mode in ("predict", "hold", "none"):
        png = tmp_path / "figs" / f"sweep-{mode}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(res["plots"]) == 3


def test_sweep_marks_the_printed_example_diverged(scenario_dir, capsys):
    res = sweep_json(
        capsys,
        str(scenario_dir / "paper-example-1.toml"),
        *("--alpha", "0,0.6", "--max-burst", "2", "--runs", "5", "--modes", "predict"),
    )
    assert res["modes"]["predict"]["diverged"] == [[True], [True]]
    assert main(["sweep", str(scenario_dir / "paper-example-1.toml"), "--modes", "guess"]) == 2


def test_sweep_text_table(stable_path, capsys):
    sweep(stable_path, alpha="0,0.5", max_burst="2", runs=5, steps=30, modes="none")
    out = capsys.readouterr().out
    assert "'none'" in out and "0.50" in out and "alpha" in out


def test_record_makes_its_folder_or_says_why_in_one_line(tmp_path, capsys):
    path = tmp_path / "new" / "deeper" / "run.mcap"
    assert main(["simulate", "formation-wedge", "--steps", "5", "--record", str(path)]) == 0
    assert read_run(path).steps == 5
    (tmp_path / "file").write_text("")
    blocked = tmp_path / "file" / "run.mcap"  # its folder would be a file
    with pytest.raises(UsageError, match=r"--record: cannot make .*file"):
        simulate("formation-wedge", steps=5, record=blocked)
    capsys.readouterr()
    assert main(["simulate", "formation-wedge", "--steps", "5", "--record", str(blocked)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--record: cannot make" in err, err
