"""The chi-square detector (agents/detector.py) against closed forms and the ground truth."""

from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest
import scipy.linalg as sl
from conftest import ROOT
from test_runtime import cli

from testudo.agents.detector import ResidualModel
from testudo.agents.detector_theory import age1_rates, sigma_offset
from testudo.agents.measures import consensus_error, offsets_of
from testudo.agents.observer import Observer
from testudo.agents.simulate import StepRecord, run_once
from testudo.agents.transform import DelayFreeTransform
from testudo.model.errors import ScenarioError
from testudo.model.scenario import Scenario, parse_scenario

WEDGE = ROOT / "scenarios" / "formation-wedge.toml"


def wedge(dos: float = 0.0, extra: str = "", false_alarm: float = 0.05) -> Scenario:
    text = WEDGE.read_text().replace("probability = 0.3", f"probability = {dos}") + extra
    text += f'\n[protocol]\ndetector = "chi2"\nfalse_alarm = {false_alarm}\n'
    return parse_scenario(text, "wedge.toml")


def verdicts(sc: Scenario, runs: int, *, burn_in: int = 30) -> tuple[list, set]:
    """(receiver, sender, step, age, statistic, accepted) of every verdict after `burn_in`,
    and the (receiver, sender, step) of every packet a deception attack changed; run r's
    steps are shifted by r * 10**6 so that runs never share a key."""
    out, changed = [], set()
    for r in range(runs):
        shift = r * 10**6

        def hook(rec: StepRecord, shift=shift) -> None:
            for b in rec.inboxes:
                changed.update((b.receiver, d.sender, d.step + shift) for d in b.deceived)
            for st in rec.states:
                out.extend((st.agent, v.sender, v.step + shift, v.age, v.statistic, v.accepted)
                           for v in st.verdicts if v.step >= burn_in)  # fmt: skip

        run_once(sc, run=r, on_step=hook)
    return out, changed


def within(rate: float, p: float, n: int, z: float = 3.5) -> bool:
    """`rate` of n Bernoulli(p) trials lies within z binomial standard errors of p."""
    return abs(rate - p) <= z * np.sqrt(p * (1 - p) / n)


@pytest.mark.process
def test_false_alarm_outside_0_1_is_one_line_naming_the_key(tmp_path):
    with pytest.raises(ScenarioError, match=r"wedge\.toml: protocol\.false_alarm: .*greater"):
        parse_scenario(WEDGE.read_text() + "\n[protocol]\nfalse_alarm = 0\n", "wedge.toml")
    path = tmp_path / "fa.toml"
    path.write_text(WEDGE.read_text() + '\n[protocol]\ndetector = "chi2"\nfalse_alarm = 1.5\n')
    out = subprocess.run(cli("check", str(path)), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "fa.toml: protocol.false_alarm" in lines[0]
    with pytest.raises(ScenarioError, match=r"protocol\.detector"):
        parse_scenario(WEDGE.read_text() + '\n[protocol]\ndetector = "cusum"\n', "wedge.toml")


def test_residual_model_is_the_steady_state_filter():
    sc = wedge()
    model = ResidualModel.of(sc)
    dyn = sc.dynamics
    tr = DelayFreeTransform(dyn)
    obs = Observer(dyn, tr.B_bar, tr.C_bar, np.zeros(dyn.n))  # filterpy, run to steady state
    for _ in range(400):
        obs.predict(np.zeros(dyn.m))
        obs.update(np.zeros(dyn.l))
    np.testing.assert_allclose(model.K, obs.K, rtol=1e-8)
    P = sl.solve_discrete_are(np.asarray(dyn.A).T, tr.C_bar.T, dyn.Q, dyn.R)
    np.testing.assert_allclose(model.S, tr.C_bar @ P @ tr.C_bar.T + dyn.R, rtol=1e-12)
    one = model.at(1)
    np.testing.assert_allclose(one.cov, model.K @ model.S @ model.K.T, rtol=1e-12)
    assert one.dof == dyn.l  # K S K^T has the rank of the outputs
    A = np.asarray(dyn.A)
    np.testing.assert_allclose(model.at(2).cov, one.cov + A @ one.cov @ A.T, rtol=1e-12)
    assert model.at(2).dof == dyn.n  # known inputs: the full rank
    assert model.at(2, (1,)).dof == dyn.n - dyn.m  # one unknown input: m fewer
    assert model.at(3, (1, 2)).threshold is None  # nothing left to test


def test_no_attack_false_alarm_rate_is_what_check_predicts():
    sc = wedge().with_overrides(steps=150)
    got, _ = verdicts(sc, runs=5)
    tested = [v for v in got if v[3] == 1]  # age 1: the closed form's packets
    rate = sum(not v[5] for v in tested) / len(tested)
    want = age1_rates(sc)
    assert len(tested) > 4000
    assert within(rate, want["true_false_alarm"], len(tested)), (rate, want)


def _attacked_age1(got: list, changed: set) -> list:
    """Verdicts on changed packets whose reference, the previous packet, was not changed."""
    return [
        v
        for v in got
        if (v[0], v[1], v[2]) in changed and v[3] == 1 and (v[0], v[1], v[2] - 1) not in changed
    ]


def _inject(sc: Scenario, sigmas: float, probability: float, reach: str) -> Scenario:
    delta = sigma_offset(ResidualModel.of(sc), sigmas)
    extra = (
        f"\n[[attack.inject]]\n{reach}\nprobability = {probability}\n"
        f"value = [{', '.join(repr(float(v)) for v in delta)}]\n"
    )
    return wedge(extra=extra).with_overrides(steps=sc.run.steps)


def test_a_10_sigma_offset_is_detected_at_least_99_percent():
    sc = _inject(wedge().with_overrides(steps=150), 10.0, 0.3, "senders = [0]")
    got, changed = verdicts(sc, runs=2)
    hit = [v for v in got if (v[0], v[1], v[2]) in changed]
    assert len(hit) > 100
    assert sum(not v[5] for v in hit) / len(hit) >= 0.99


def test_a_half_sigma_offset_is_detected_at_the_non_central_chi2_rate():
    base = wedge().with_overrides(steps=200)
    sc = _inject(base, 0.5, 0.4, "")  # every edge
    got, changed = verdicts(sc, runs=4)
    hit = _attacked_age1(got, changed)
    rate = sum(not v[5] for v in hit) / len(hit)
    want = age1_rates(sc, sigma_offset(ResidualModel.of(sc), 0.5))["detection_rate"]
    assert want > 1.3 * age1_rates(sc)["true_false_alarm"]  # the offset is seen at all
    assert len(hit) > 500
    assert within(rate, want, len(hit)), (rate, want, len(hit))


def test_detector_brings_a_large_injection_closer_to_dos_only(tmp_path):
    """Formation error over the attack window: DoS only, injection, injection + detector."""
    extra = "\n[[attack.inject]]\nsenders = [0]\nstart = 100\nvalue = [1.0, -1.0, 0.0, 0.0]\n"
    dos_text = WEDGE.read_text()
    dos = parse_scenario(dos_text, "w.toml")
    inj = parse_scenario(dos_text + extra, "w.toml")
    det = wedge(0.3, extra, false_alarm=0.01)
    err = {}
    for name, sc in (("dos", dos), ("inject", inj), ("detector", det)):
        tr = run_once(sc)
        err[name] = float(consensus_error(tr.z, offsets_of(sc))[100:200].mean())
    assert err["detector"] < err["inject"]
    assert err["detector"] - err["dos"] < 0.5 * (err["inject"] - err["dos"]), err


@pytest.mark.process
def test_compare_and_analyze_show_the_detector_against_dos_only(tmp_path):
    extra = "\n[[attack.inject]]\nsenders = [0]\nstart = 100\nvalue = [1.0, -1.0, 0.0, 0.0]\n"
    det = '\n[protocol]\ndetector = "chi2"\nfalse_alarm = 0.01\n'
    paths = []
    for name, text in (("dos", ""), ("inject", extra), ("guarded", extra + det)):
        p = tmp_path / f"{name}.toml"
        p.write_text(WEDGE.read_text() + text)
        paths.append(str(p))
    out = subprocess.run(cli("compare", *paths, "--steps", "200", "--json"), capture_output=True,
                         text=True, timeout=300, cwd=ROOT)  # fmt: skip
    assert out.returncode == 0, out.stderr
    dos, inj, guarded = json.loads(out.stdout)["runs"]
    assert dos["detector"] is None and inj["detector"] is None
    d = guarded["detector"]
    assert d["nominal_false_alarm"] == 0.01
    assert set(d["per_receiver"]) == {"1", "2", "3", "4", "5", "6"}
    assert {"false_alarm_rate", "detection_rate"} <= d.keys()
    assert d["detection_rate"] > 0.5 and d["false_alarm_rate"] < 0.05
    assert guarded["deception"]["inject[0]"]["changed"] == inj["deception"]["inject[0]"]["changed"]

    def mean(r, lo, hi):
        return float(np.mean(r["ms_consensus_error"][lo:hi]))

    assert mean(guarded, 100, 200) - mean(dos, 100, 200) < 0.2 * (
        mean(inj, 100, 200) - mean(dos, 100, 200)
    )
    wide = {**os.environ, "COLUMNS": "200"}
    table = subprocess.run(cli("compare", *paths, "--steps", "200"), capture_output=True,
                           text=True, timeout=300, cwd=ROOT, env=wide)  # fmt: skip
    assert table.returncode == 0, table.stderr
    for row in ("detector", "packets deceived", "false-alarm rate", "detection rate"):
        assert row in table.stdout
