"""The float64 precision horizon, the leader frame and divergence by growth rate.

The paper's A has |eig| = 1.118: in absolute coordinates the states grow as 1.118^k and the
consensus error, a difference of them, is swamped by rounding after a few hundred steps. The
leader frame is exact and has no such horizon.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from testudo.agents.batched import simulate_batch
from testudo.agents.measures import consensus_error, diverged, growing, growth_factor, offsets_of
from testudo.agents.precision import EPS, attack_free_floor, leader_scale, precision_horizon
from testudo.agents.simulate import run_once
from testudo.analysis.metrics import analyse
from testudo.analysis.reader import read_run
from testudo.analysis.report import _did
from testudo.dashboard.status import horizon_step, render_status
from testudo.dashboard.store import Snapshot
from testudo.frontend.cli import main
from testudo.frontend.commands.simulate import resolve_frame, simulate
from testudo.frontend.errors import UsageError
from testudo.model.scenario import load_scenario, parse_scenario
from testudo.network.simulated import record_run


@pytest.fixture
def robust(scenario_dir):
    return load_scenario(scenario_dir / "paper-example-1-robust.toml")


def test_growth_factor_against_closed_form():
    k = np.arange(200)
    assert growth_factor(3.0 * 1.25**k) == pytest.approx(1.25, rel=1e-12)
    assert growth_factor(7.5 * 0.9**k) == pytest.approx(0.9, rel=1e-12)
    assert growth_factor(np.array([1.0, np.inf] * 10)) == float("inf")
    rng = np.random.default_rng(0)
    flat = 7.5 * np.exp(0.3 * rng.standard_normal(500))  # a noisy floor: no trend
    assert not growing(flat) and not diverged(flat)
    assert growing(1.05**k) and diverged(1.05**k)


def test_diverged_looks_only_before_the_horizon():
    ms = np.concatenate([np.full(300, 7.5), 7.5 * 1.25 ** np.arange(300)])  # digits lost at 300
    assert diverged(ms)
    assert not diverged(ms, valid=300)
    assert diverged(np.concatenate([1.1 ** np.arange(300), np.full(300, np.nan)]), valid=300)


@pytest.mark.parametrize("mode", ["predict", "hold", "none"])
def test_frames_agree_within_the_horizon(robust, mode):
    sc = dataclasses.replace(robust, compensation=mode).with_overrides(steps=260)
    a = simulate_batch(sc, 8, trajectories=True)
    b = simulate_batch(sc, 8, trajectories=True, frame="leader")
    assert a.frame == "absolute" and b.frame == "leader"
    K = precision_horizon(robust).step
    assert K is not None and K > 260
    # The states: x_i - x_0 in absolute coordinates is x_i in the leader frame, to 1e-9 of |x|.
    rel = np.abs((a.x - a.x[:, :, :1]) - b.x).max(axis=(2, 3)) / np.abs(a.x).max(axis=(2, 3))
    assert rel.max() < 1e-9
    err = (a.x_hat - a.z[:, :, :1]) - b.x_hat
    assert (np.abs(err).max(axis=(2, 3)) / np.abs(a.x).max(axis=(2, 3))).max() < 1e-9
    # The consensus error, to 1e-9 relative while the rounding is 1e-11 of the RMS floor.
    fine = precision_horizon(robust, fraction=1e-11).step
    assert 60 < fine < K
    if mode != "none":  # "none" diverges with the leader: its error is as large as |x|
        r = np.abs(a.ms[:, :fine] - b.ms[:, :fine]) / b.ms[:, :fine]
        assert r.max() < 1e-9


def test_past_the_horizon_only_the_leader_frame_keeps_the_floor(robust):
    sc = robust.with_overrides(steps=700)
    K = precision_horizon(sc).step
    with np.errstate(over="ignore", invalid="ignore"):
        a = simulate_batch(sc, 20).ms.mean(axis=0)
    b = simulate_batch(sc, 20, frame="leader").ms.mean(axis=0)
    before = b[100:K].mean()
    assert a[100:K].mean() == pytest.approx(before, rel=0.02)
    assert b[-200:].mean() == pytest.approx(before, rel=0.15)  # 20 runs: a noisy floor
    assert a[-200:].mean() > 1e6 * before  # rounding of |x| ~ 1e30, not the loop
    assert 1.2 < growth_factor(a[-200:]) < 1.3  # rho(A)^2 = 1.25 per step: loss of digits
    assert not diverged(a, valid=K) and not diverged(b)


@pytest.mark.slow
def test_robust_example_settles_over_2000_steps_in_the_leader_frame(robust):
    sc = robust.with_overrides(steps=2000)
    ms = simulate_batch(sc, 200, draws="fast", frame="leader").ms.mean(axis=0)
    assert not diverged(ms)
    assert ms[-500:].mean() == pytest.approx(ms[100:281].mean(), rel=0.10)


@pytest.mark.parametrize("frame", ["absolute", "leader"])
def test_printed_gains_diverge_in_both_frames(scenario_dir, frame):
    sc = load_scenario(scenario_dir / "paper-example-1.toml").with_overrides(steps=200)
    with np.errstate(over="ignore", invalid="ignore"):
        ms = simulate_batch(sc, 10, frame=frame).ms.mean(axis=0)
    K = precision_horizon(sc).step
    assert diverged(ms, valid=K if frame == "absolute" else None)
    assert growth_factor(ms[50:K]) > 1.3  # rho(A_x)^2 = 1.23^2 per step


def test_attack_free_floor_against_monte_carlo(robust):
    free = dataclasses.replace(robust, attack=dataclasses.replace(robust.attack, probability=0.0))
    model = attack_free_floor(free)
    ms = simulate_batch(free.with_overrides(steps=400), 200, frame="leader").ms.mean(axis=0)
    assert model == pytest.approx(ms[100:].mean(), rel=0.03)
    hz = precision_horizon(free)
    assert hz.floor_model == "lyapunov" and hz.floor == model


def test_check_json_horizon_against_an_independent_computation(robust, capsys):
    assert main(["check", "--json", robust.path]) == 0
    out = json.loads(capsys.readouterr().out)
    hz = precision_horizon(robust)
    assert out["precision_horizon"] == hz.step and out["precision"]["floor_model"] == "exact"
    # The leader's real states from 64 absolute runs, the floor from the leader frame.
    sc = robust.with_overrides(steps=hz.step + 40)
    with np.errstate(over="ignore", invalid="ignore"):
        x0 = simulate_batch(sc, 32, trajectories=True).x[:, :, 0]
    rms = np.sqrt(np.mean(np.sum(x0**2, axis=-1), axis=0))
    ms = simulate_batch(robust.with_overrides(steps=400), 32, frame="leader").ms.mean(axis=0)
    floor = ms[200:].mean()
    K = int(np.flatnonzero(EPS * rms > 0.01 * np.sqrt(floor))[0])
    assert abs(K - hz.step) <= 2
    assert hz.floor == pytest.approx(floor, rel=0.1)
    # The deterministic part alone: |A^k x0 + ...| by a plain loop.
    A, B = np.array(robust.dynamics.A), np.array(robust.dynamics.B)
    x, u0 = np.array(robust.agents[0].x0), np.array(robust.leader_input)
    for k in range(hz.step):
        x = A @ x + (B @ u0 if k >= robust.dynamics.h1 else 0)
    assert leader_scale(robust, hz.step + 1)[-1] == pytest.approx(np.linalg.norm(x), rel=1e-3)


@pytest.mark.slow
def test_no_horizon_for_a_stable_plant(scenario_dir, capsys):
    path = scenario_dir / "formation-wedge.toml"
    hz = precision_horizon(load_scenario(path))
    assert hz.step is None and hz.rho_A <= 1 and hz.floor is None
    assert main(["check", "--json", str(path)]) == 0
    assert json.loads(capsys.readouterr().out)["precision_horizon"] is None
    assert main(["check", str(path)]) == 0
    assert "float64 precision horizon: none" in capsys.readouterr().out


def test_printed_gains_fall_back_to_the_noise_bound(scenario_dir):
    sc = load_scenario(scenario_dir / "paper-example-1.toml")
    hz = precision_horizon(sc)
    assert hz.floor_model.startswith("2 tr(Q)")
    assert hz.floor == pytest.approx(2 * np.trace(sc.dynamics.Q))


def test_bad_frame_is_rejected(robust):
    with pytest.raises(ValueError, match="frame: 'relative' is not one of absolute, leader"):
        simulate_batch(robust, 1, frame="relative")


def test_simulate_reports_precision_lost_not_divergence(robust, capsys):
    argv = ["simulate", robust.path, "--runs", "20", "--steps", "400", "--json"]
    assert main([*argv, "--frame", "absolute"]) == 0
    a = json.loads(capsys.readouterr().out)
    K = precision_horizon(robust).step
    assert a["frame"] == "absolute" and a["precision_lost_from"] == K == a["precision_horizon"]
    assert not a["diverged"] and a["ms_consensus_error"][-1] > 1e6 * a["noise_floor"]
    assert main(argv) == 0  # rho(A) > 1: the leader frame by default
    b = json.loads(capsys.readouterr().out)
    assert b["frame"] == "leader" and b["precision_lost_from"] is None and not b["diverged"]
    assert b["noise_floor"] == pytest.approx(a["noise_floor"], rel=0.15)
    assert main([*argv[:-1], "--frame", "absolute"]) == 0
    text = capsys.readouterr().out
    assert f"precision lost from step {K}" in text and "DIVERGES" not in text


@pytest.mark.parametrize("mode", ["predict", "hold", "none"])
def test_per_agent_loop_in_the_leader_frame_equals_the_batched_engine(robust, mode):
    sc = dataclasses.replace(robust, compensation=mode).with_overrides(steps=120)
    b = simulate_batch(sc, 2, trajectories=True, frame="leader")
    for r in range(2):
        tr = run_once(sc, run=r, frame="leader")
        ms = consensus_error(tr.z, offsets_of(sc))
        np.testing.assert_allclose(ms, b.ms[r], rtol=1e-11)
        scale = np.abs(b.x[r]).max()
        assert np.abs(tr.x - b.x[r]).max() < 1e-12 * scale
        assert np.array_equal(tr.attacked, b.attacked[r])
    absolute = run_once(sc, run=1)
    assert np.abs((absolute.x - absolute.x[:, :1]) - tr.x).max() < 1e-9 * np.abs(absolute.x).max()


def test_sweep_uses_the_leader_frame_by_default(robust, capsys):
    argv = ["sweep", robust.path, "--alpha", "0.6", "--max-burst", "2", "--runs", "8"]
    argv += ["--steps", "400", "--modes", "predict", "--json"]
    assert main(argv) == 0
    lead = json.loads(capsys.readouterr().out)
    assert main([*argv, "--frame", "absolute"]) == 0
    absolute = json.loads(capsys.readouterr().out)
    K = precision_horizon(robust).step
    assert lead["frame"] == "leader" and lead["modes"]["predict"]["precision_lost_from"] == [[None]]
    assert absolute["modes"]["predict"]["precision_lost_from"] == [[K]]
    assert (
        lead["modes"]["predict"]["diverged"]
        == [[False]]
        == absolute["modes"]["predict"]["diverged"]
    )


@pytest.mark.slow  # a long recorded run: in make test, not make check
def test_recorded_run_carries_the_horizon_and_analyze_says_digits_not_divergence(
    robust, scenario_dir, tmp_path, capsys
):
    K = precision_horizon(robust).step
    path = tmp_path / "long.mcap"
    assert main(["simulate", robust.path, "--steps", str(K + 160), "--record", str(path)]) == 0
    capsys.readouterr()
    run = read_run(path)
    assert run.run_info["precision_horizon"] == K
    m = analyse(run)
    assert m["precision_lost_from"] == K and not m["diverged"]
    assert m["growth"]["cause"] == "precision"
    assert m["growth"]["growth_after"] == pytest.approx(1.118034**2, rel=0.1)
    assert "precision lost from step" in _did(m, m["theorem1"])
    # The printed gains diverge within the horizon: the loop, by its growth rate.
    printed = load_scenario(scenario_dir / "paper-example-1.toml").with_overrides(steps=150)
    record_run(printed, tmp_path / "printed.mcap")
    p = analyse(read_run(tmp_path / "printed.mcap"))
    assert p["diverged"] and p["growth"]["cause"] == "loop" and p["precision_lost_from"] is None
    assert p["growth"]["growth_before"] > 1.3


def test_dashboard_status_marks_precision_lost(robust):
    def snap(k: int) -> Snapshot:
        n = len(robust.agents)
        return Snapshot(
            version=0,
            steps=np.array([k]),
            x=np.zeros((1, n, 2)),
            z=np.zeros((1, n, 2)),
            planar=np.zeros((1, n, 2)),
            attacked=np.zeros((1, n), dtype=bool),
            has_proxy=np.array([True]),
            latest_step=k,
            dropped_edges=(),
            proxy_step=k,
            applied=(),
            step_rate=0.0,
        )

    kw = dict(verdict="holds", alpha=0.6, max_burst=2, modes={}, clock="running", pace_hz=None)
    K = horizon_step(robust)
    late = render_status(robust, "r", snap(K), precision_horizon=K, **kw)
    assert f"precision lost from step {K}" in late
    assert "precision lost" not in render_status(
        robust, "r", snap(K - 1), precision_horizon=K, **kw
    )


@pytest.mark.zenoh
def test_run_past_the_horizon_warns_once_and_records_it(robust, tmp_path):
    K = precision_horizon(robust).step
    argv = [sys.executable, "-P", "-m", "testudo", "run", "paper-example-1-robust"]
    argv += ["--steps", str(K + 5), "--no-dashboard", "--no-auth", "--quiet"]
    argv += ["--out", str(tmp_path / "run")]
    proc = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    warnings = [ln for ln in proc.stderr.splitlines() if "precision horizon" in ln]
    assert len(warnings) == 1 and f"(step {K})" in warnings[0], proc.stderr
    assert "simulate --frame leader" in warnings[0]
    assert read_run(tmp_path / "run").run_info["precision_horizon"] == K
    assert f"(precision lost from step {K})" in proc.stdout


def test_record_stays_absolute(robust, tmp_path):
    with pytest.raises(UsageError, match="--record: records the runtime's absolute coordinates"):
        simulate(Path(robust.path), record=tmp_path / "x.mcap", frame="leader")
    with pytest.raises(ValueError, match="frame: 'world' is not one of absolute, leader"):
        run_once(robust, frame="world")


@pytest.mark.parametrize("mode", ["predict", "hold", "none"])
def test_leader_frame_with_delay_models_is_exact_in_both_engines(robust, mode):
    text = Path(robust.path).read_text() + DELAY
    sc = dataclasses.replace(parse_scenario(text, "delayed.toml"), compensation=mode)
    sc = sc.with_overrides(steps=150)
    a = simulate_batch(sc, 3, trajectories=True)
    b = simulate_batch(sc, 3, trajectories=True, frame="leader")
    scale = np.abs(a.x).max(axis=(2, 3))
    assert (np.abs((a.x - a.x[:, :, :1]) - b.x).max(axis=(2, 3)) / scale).max() < 1e-9
    np.testing.assert_allclose(a.ms[:, :60], b.ms[:, :60], rtol=1e-9)
    tr = run_once(sc, run=2, frame="leader")
    np.testing.assert_allclose(consensus_error(tr.z, offsets_of(sc)), b.ms[2], rtol=1e-11)
    assert resolve_frame(sc, "auto") == "leader"


DELAY = """
[[attack.delay]]
max_steps = 4
distribution = "uniform"
"""
