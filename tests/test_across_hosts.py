"""An agent on "another host": it reaches the hub on an extra --listen address, with its own
per-run credentials (access control on), fetches the scenario and gives the simulator's states.

127.0.0.2 stands in for the other host's view of the hub: the run's own processes stay on
127.0.0.1, the external agent can only use the extra endpoint.
"""

from __future__ import annotations

import json
import os
import subprocess

import pytest
from conftest import ROOT
from test_runtime import (
    assert_same_states,
    cli,
    finish,
    leftovers,
    read_mcap,
    reference,
    states,
)

from testudo.model.scenario import load_scenario
from testudo.network.session import free_port
from testudo.network.tls import make_test_ca

WEDGE = ROOT / "scenarios" / "formation-wedge.toml"

pytestmark = pytest.mark.zenoh


@pytest.mark.parametrize("scheme", ["tcp", "tls"])
def test_external_agent_joins_through_an_extra_listen_endpoint_with_its_credentials(
    tmp_path, scheme
):
    sc = load_scenario(WEDGE).with_overrides(steps=40, seed=5)
    out, port = tmp_path / "run", free_port()
    endpoint = f"{scheme}/127.0.0.2:{port}"
    hub_tls, agent_tls = [], []
    if scheme == "tls":  # the README's multi-host recipe, with a CA made here
        ca = make_test_ca(tmp_path / "ca", hosts=["127.0.0.2"])
        hub_tls = ["--tls-cert", str(ca.server_certificate), "--tls-key", str(ca.server_key)]
        agent_tls = ["--tls-ca", str(ca.ca_certificate)]
    run_id = f"farhost{scheme}"
    proc = subprocess.Popen(
        cli("run", str(WEDGE), "--steps", "40", "--seed", "5", "--out", str(out),
            "--run-id", run_id, "--no-dashboard", "--quiet", "--external", "3",
            "--listen", endpoint, *hub_tls),
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:
        cred = out / "credentials" / "agent-3.cred"
        line = proc.stdout.readline().decode()  # printed once the run waits for agent 3
        assert "waiting for external agents [3]" in line, line
        assert cred.exists()
        argv = cli("agent", "--connect", endpoint, "--run-id", run_id, "--id", "3", *agent_tls)
        env = {**os.environ, "TESTUDO_CREDENTIALS": str(cred)}
        agent = subprocess.run(argv, cwd=ROOT, capture_output=True, timeout=120, env=env)
        text = finish(proc)
    finally:
        if proc.poll() is None:  # a failed wait must not leave the run behind
            proc.kill()
            proc.wait(timeout=30)
    assert agent.returncode == 0, agent.stderr.decode()
    assert proc.returncode == 0, text
    assert_same_states(states(read_mcap(out / "run.mcap")), reference(sc, tmp_path))
    assert leftovers(run_id) == []


def test_analyze_takes_the_run_folder(tmp_path, capsys):
    """`testudo analyze runs/<run>/` (the README's form) reads the folder's segments."""
    from testudo.frontend.cli import main
    from testudo.network.simulated import record_run

    sc = load_scenario(WEDGE).with_overrides(steps=30)
    record_run(sc, tmp_path / "run.mcap")
    assert main(["analyze", str(tmp_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 30
