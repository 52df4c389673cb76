"""The roles' plain argv parser (testudo/frontend/commands/argv.py) against tyro, on the launcher's
argv.

The launcher starts each role with an argv it builds itself; the role parses it without tyro
(importing tyro and building its parser is a large part of a role's start-up). Both parsers
must give the same keyword arguments for every argv the launcher builds, and anything else
must go to tyro.
"""

from __future__ import annotations

import functools
import subprocess
import sys
from pathlib import Path

import pytest

from testudo.agents.precision import precision_horizon
from testudo.frontend import cli, run_drive
from testudo.frontend.commands.argv import parse_plain
from testudo.frontend.run_processes import Child, Launch, Run
from testudo.model.messages import State, encode
from testudo.model.scenario import load_scenario

HUB = "tcp/127.0.0.1:7447"


def _launcher_argvs(tmp_path: Path) -> list[list[str]]:
    """Every role argv the launcher writes, over the Launch options that change them."""
    wedge = load_scenario("formation-wedge").with_overrides(steps=5, seed=3)
    unstable = load_scenario("paper-example-1").with_overrides(steps=5)  # a precision horizon
    out: list[list[str]] = []
    cases = [
        (Launch(scenario=Path(wedge.path)), wedge),
        (Launch(scenario=Path(unstable.path), proxy_in_hub=True, agents_per_process=3,
                         segment_mib=4, pace=12.5, step_timeout=0.5, restart=True), unstable),
    ]  # fmt: skip
    for n, (cfg, sc) in enumerate(cases):
        run = Run(cfg, sc, f"run-{n}", tmp_path / str(n), HUB)
        started: list[Child] = []

        def start(role, argv, *, finite, user=None, env=None, restarts=0, started=started):
            started.append(Child(role, None, finite, user=user, argv=tuple(argv)))
            out.append(list(argv))

        run.start = start  # type: ignore[method-assign]
        run_drive.start_roles(run)
        # the recorder last, with the horizon computed while the others start
        assert started[-1].role == "recorder" and run.horizon == precision_horizon(sc).step
        assert ("--precision-horizon" in started[-1].argv) == (sc is unstable)
        run.done = 2
        for i in sc.agent_ids:
            zero = [0.0] * sc.dynamics.n
            run.last_state[i] = encode(State(2, i, zero, zero, zero, [0.0]))
        # the hub's argv, as run_drive._start_hub writes it with every option
        hub = ["router", "--listen", HUB, "--run-id", run.run_id, *run.scenario_args(),
               "--listen", "tls/0.0.0.0:7448", "--tls-cert", "c.pem", "--tls-key", "k.pem",
               "--auth", "users.txt", "--proxy", "--step-timeout", "0.5"]  # fmt: skip
        out.append(hub)
        started.append(Child("router", None, False, argv=tuple(hub)))
        # a restart of each: --start-step (proxy; the hub hosting it), --done, --out, --resume
        for dead in list(started):
            run_drive.restart(run, dead)
    return out


def _by_tyro(name: str, args: list[str]) -> dict:
    fn = cli.command(name)

    @functools.wraps(fn)
    def keywords(**kwargs):
        return kwargs

    return cli.tyro_cli(name, args, fn=keywords)


def test_both_parsers_agree_on_every_argv_the_launcher_writes(tmp_path):
    argvs = _launcher_argvs(tmp_path)
    roles = {a[0] for a in argvs}
    assert roles == set(cli.ROLES)
    flags = {f for a in argvs for f in a if f.startswith("--")}
    for flag in ("--start-step", "--done", "--resume", "--precision-horizon", "--wait-for",
                 "--proxy", "--ids", "--segment-mib"):  # fmt: skip
        assert flag in flags
    hub_restarts = [a for a in argvs if a[0] == "router" and "--start-step" in a]
    assert hub_restarts and all("--proxy" in a for a in hub_restarts)
    for argv in argvs:
        plain = parse_plain(cli.command(argv[0]), argv[1:])
        assert plain is not None, argv
        assert plain == _by_tyro(argv[0], argv[1:]), argv


def test_the_clock_waits_for_each_repeated_role():
    argv = ["--connect", HUB, "--run-id", "r", "--wait-for", "recorder", "--wait-for", "launcher",
            "--done", "-1", "--pace", "2"]  # fmt: skip
    plain = parse_plain(cli.command("clock"), argv)
    assert plain is not None
    assert (plain["wait_for"], plain["done"], plain["pace"]) == (("recorder", "launcher"), -1, 2.0)
    assert plain == _by_tyro("clock", argv)


@pytest.mark.parametrize(
    "args",
    [
        ["--help"],
        ["--connect", HUB],  # --run-id is required
        ["--connect", HUB, "--run-id", "r", "--steps", "many"],
        ["--connect", HUB, "--run-id", "r", "--steps"],
        ["--connect", HUB, "--run-id", "r", "--step", "3"],
        ["--connect", HUB, "--run-id=r"],
        ["--connect", HUB, "--run-id", "r", "--seed", "1", "--seed", "2"],
        ["--connect", "--run-id", "r"],
        ["extra", "--connect", HUB, "--run-id", "r"],
    ],
)
def test_anything_else_goes_to_tyro(args):
    assert parse_plain(cli.command("proxy"), args) is None


def test_a_bad_value_gets_tyros_error(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["proxy", "--connect", HUB, "--run-id", "r", "--steps", "many"])
    assert info.value.code == 2
    assert "--steps" in capsys.readouterr().err


@pytest.mark.process
def test_a_launched_role_runs_without_tyro():
    """The whole process: the plain argv reaches the role, which exits 2 on its own check."""
    argv = [sys.executable, "-X", "importtime", "-P", "-m", "testudo", "clock",
            "--connect", "tcp/127.0.0.1:9", "--run-id", "r", "--pace", "-1"]  # fmt: skip
    done = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "testudo: error: --pace: -1.0 is negative" in done.stderr
    imported = {line.split("|")[-1].strip() for line in done.stderr.splitlines() if "|" in line}
    assert "testudo.network.clock" in imported  # (importlib's imports are not listed)
    assert not {m for m in imported if m.split(".")[0] in ("tyro", "pydantic")}
