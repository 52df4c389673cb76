"""The parent watch of a role (network/role.py, Lifetime): a role started by the launcher
stops when the launcher dies, even when it dies by kill -9 while the role is still starting,
and even when the role's main thread is blocked and never polls."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from testudo.network.role import PARENT_ENV

pytestmark = pytest.mark.process
DEADLINE_S = 30.0

# A launcher in miniature: it starts one role with its pid in PARENT_ENV, as the launcher's
# _Run.start does, then exits at once (late) or waits to be killed (blocked).
_LAUNCHER = """
import os, subprocess, sys, time
env = {**os.environ, sys.argv[2]: str(os.getpid())}
subprocess.Popen([sys.executable, "-c", sys.argv[1]], env=env)
if sys.argv[3] == "wait":
    time.sleep(60)
"""
# Re-parented before it makes its Lifetime: the launcher died while it was importing.
_LATE_ROLE = f"""
import os, sys, time
parent = int(os.environ["{PARENT_ENV}"])
end = time.monotonic() + {DEADLINE_S}
while os.getppid() == parent and time.monotonic() < end:
    time.sleep(0.01)
from testudo.network.role import Lifetime
print("orphan" if os.getppid() != parent else "parent alive", Lifetime().done(), flush=True)
"""
# Blocked in a wait that only the stop flag ends (no poll of done()).
_BLOCKED_ROLE = f"""
from testudo.network.role import Lifetime
life = Lifetime()
print("ready", flush=True)
print("stopped" if life.stop.wait({DEADLINE_S}) else "never told", flush=True)
"""


def test_a_role_whose_launcher_died_before_its_lifetime_began_stops():
    launcher = subprocess.run(
        [sys.executable, "-c", _LAUNCHER, _LATE_ROLE, PARENT_ENV, "exit"],
        capture_output=True, text=True, timeout=2 * DEADLINE_S,
    )  # fmt: skip
    assert launcher.stdout.split() == ["orphan", "True"], launcher.stdout + launcher.stderr


def test_the_kernel_tells_a_blocked_role_that_its_launcher_was_killed():
    launcher = subprocess.Popen(
        [sys.executable, "-c", _LAUNCHER, _BLOCKED_ROLE, PARENT_ENV, "wait"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert launcher.stdout.readline().strip() == "ready"
        os.kill(launcher.pid, signal.SIGKILL)
        launcher.wait()
        rest = launcher.stdout.read()  # EOF when the role exits
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    assert rest.strip() == "stopped"
