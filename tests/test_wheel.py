"""testudo as a user installs it: a wheel in a fresh venv, run from a project folder whose own
`agents/`, `network/`, `analysis/` and `dashboard/` packages would shadow ours.

The wheel is built from the checkout's files (tracked and new, not ignored ones) and installed
with pip into a venv outside the checkout; its dependencies come from the package index (pip's
cache makes a second run fast). A user's controller beside a scenario in that folder runs
through `simulate --record` and `run` to equal records.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from testudo.analysis.reader import read_run

SHADOWS = ("agents", "network", "analysis", "dashboard")
pytestmark = [pytest.mark.zenoh, pytest.mark.slow]


def _sh(*argv, cwd: Path, timeout: float = 900, check: bool = True, env=None):
    out = subprocess.run(
        [str(a) for a in argv], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env
    )
    if check and out.returncode != 0:
        raise AssertionError(f"{argv} exited {out.returncode}:\n{out.stdout[-2000:]}\n{out.stderr}")
    return out


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> dict:
    """{wheel, venv, project}: the built wheel, a venv with it installed, a user's folder."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    files = _sh("git", "ls-files", "--cached", "--others", "--exclude-standard", cwd=ROOT)
    for rel in files.stdout.splitlines():
        if (ROOT / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / rel, src / rel)
    dist = tmp / "dist"
    _sh(sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", dist, src, cwd=tmp)
    (wheel,) = dist.glob("testudo-*.whl")
    venv = tmp / "venv"
    _sh(sys.executable, "-m", "venv", venv, cwd=tmp)
    _sh(venv / "bin" / "python", "-m", "pip", "install", "-q", wheel, cwd=tmp)
    project = tmp / "my-project"
    for name in SHADOWS:  # a user's own packages of the same names, each failing on import
        (project / name).mkdir(parents=True)
        (project / name / "__init__.py").write_text(f"raise ImportError('the user\\'s {name}')\n")
    return {"wheel": wheel, "venv": venv, "project": project}


def test_the_wheel_installs_one_top_level_package_with_its_scenarios(installed):
    names = zipfile.ZipFile(installed["wheel"]).namelist()
    tops = {n.split("/")[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"testudo"}
    for sub in (
        "model",
        "logformat",
        "agents",
        "network",
        "analysis",
        "dashboard",
        "api",
        "frontend",
        "frontend/commands",
        "frontend/bench",
    ):
        assert f"testudo/{sub}/__init__.py" in names
    assert "testudo/scenarios/paper-example-1.toml" in names
    assert "testudo/logformat/schemas/foxglove.SceneUpdate.json" in names  # the recorder reads it
    assert not any(n.startswith("tests/") for n in names)


def test_a_users_folder_cannot_shadow_testudo(installed):
    bin_, project = installed["venv"] / "bin", installed["project"]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    listed = _sh(bin_ / "testudo", "scenarios", cwd=project, env=env).stdout.splitlines()
    assert any(line.startswith("paper-example-1 ") for line in listed), listed
    check = json.loads(_sh(bin_ / "testudo", "check", "paper-example-1", "--json",
                           cwd=project, env=env).stdout)  # fmt: skip
    assert check["schur"] is False and check["rho_closed_loop"] > 1.2
    argv = ("simulate", "formation-wedge", "--runs", "5", "--steps", "50", "--json")
    sim = json.loads(_sh(bin_ / "testudo", *argv, cwd=project, env=env).stdout)
    assert sim["runs"] == 5 and len(sim["ms_consensus_error"]) == 50 and not sim["diverged"]
    run = _sh(bin_ / "testudo", "run", "formation-wedge", "--no-dashboard", "--steps", "30",
              "--quiet", "--out", project / "runs" / "one", cwd=project, env=env)  # fmt: skip
    assert "steps completed: 30 of 30" in run.stdout, run.stdout
    assert (project / "runs" / "one" / "run.mcap").stat().st_size > 0
    # and plain Python in that venv has no top-level `agents` at all
    bare = _sh(bin_ / "python", "-c", "import agents", cwd=installed["venv"], check=False, env=env)
    assert bare.returncode != 0 and "No module named 'agents'" in bare.stderr


def test_bench_runs_from_the_wheel(installed):
    code = (
        "from testudo.model.scenario import find_scenario, shipped_dir; "
        "p = find_scenario('paper-example-1-designed'); "
        "print(p.is_relative_to(shipped_dir()), 'site-packages' in str(p))"
    )
    out = _sh(installed["venv"] / "bin" / "python", "-c", code, cwd=installed["project"])
    assert out.stdout.split() == ["True", "True"]
    bench = _sh(installed["venv"] / "bin" / "testudo", "bench", "--quick", "--json",
                cwd=installed["project"])  # fmt: skip
    figures = json.loads(bench.stdout)
    assert figures["lockstep_steps_per_s"] > 0 and figures["mc_speedup_vs_loop"] > 1
    assert figures["recorder_lost"] == 0


USER_CONTROLLER = '''
import numpy as np
from testudo import Controller, ControllerContext, Observation


class Dithered(Controller):
    """(9) scaled by k, plus a small dither drawn from the context's seed."""

    def __init__(self, ctx: ControllerContext, *, k: float = 1.0, dither: float = 0.0) -> None:
        super().__init__(ctx)
        self.k, self.dither = k, dither
        self.rng = np.random.default_rng(ctx.seed)

    def control(self, obs: Observation) -> np.ndarray:
        me = obs.x_hat - self.ctx.offset
        drive = np.zeros_like(me)
        for nb in obs.neighbours:
            if nb.x_hat is not None:
                drive = drive + nb.weight * ((nb.x_hat - nb.offset) - me)
        noise = self.dither * self.rng.standard_normal(self.ctx.m)
        return self.k * (self.ctx.gain @ drive) + obs.leader_input + noise
'''


def test_a_users_controller_next_to_a_scenario_runs_in_simulate_and_run_alike(installed):
    """A controller in a file beside a scenario in the user's folder (whose own agents/ and
    network/ would shadow testudo's), through `simulate --record` and `run`: equal records."""
    names = zipfile.ZipFile(installed["wheel"]).namelist()
    assert "testudo/scenarios/paper_protocol.py" in names  # the shipped examples
    bin_, project = installed["venv"] / "bin", installed["project"]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    exp = project / "experiment"
    exp.mkdir()
    (exp / "my_controller.py").write_text(USER_CONTROLLER)
    wedge = (ROOT / "scenarios" / "formation-wedge.toml").read_text()
    (exp / "mine.toml").write_text(
        wedge + '\n[protocol]\ncontroller = "my_controller.py:Dithered"\n'
        "[protocol.params]\nk = 0.8\ndither = 0.001\n"
    )
    sim = _sh(bin_ / "testudo", "simulate", "experiment/mine.toml", "--steps", "30",
              "--record", exp / "sim.mcap", cwd=project, env=env)  # fmt: skip
    assert "controller Dithered (my_controller.py:Dithered): per-agent reference loop" in sim.stderr
    run = _sh(bin_ / "testudo", "run", "experiment/mine.toml", "--no-dashboard", "--steps", "30",
              "--quiet", "--out", exp / "run", cwd=project, env=env)  # fmt: skip
    assert "steps completed: 30 of 30" in run.stdout, run.stdout
    got, want = read_run(exp / "run" / "run.mcap"), read_run(exp / "sim.mcap")
    for field in ("x", "z", "x_hat", "u"):
        np.testing.assert_array_equal(getattr(got, field), getattr(want, field), err_msg=field)
    assert got.scenario.controller.kwargs == {"k": 0.8, "dither": 0.001}
    # the dither is there (k = 0.8 alone would give other inputs than (9), but not noise)
    plain = (exp / "mine.toml").read_text().replace("dither = 0.001", "dither = 0.0")
    (exp / "plain.toml").write_text(plain)
    _sh(bin_ / "testudo", "simulate", "experiment/plain.toml", "--steps", "30",
        "--record", exp / "plain.mcap", cwd=project, env=env)  # fmt: skip
    assert not np.array_equal(read_run(exp / "plain.mcap").u, want.u)
