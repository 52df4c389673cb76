"""testudo's one error hierarchy: every error testudo raises on purpose is a TestudoError.

Each layer raises its own domain error; the CLI (testudo/frontend/cli.py) maps any TestudoError to
one line on stderr and exit status 2. The messages are one line that names the file, the key
or the flag, and what is wrong.
"""

from __future__ import annotations


class TestudoError(Exception):
    """The root: something the user (a file, a flag, a peer) got wrong; the message is one line."""

    __test__ = False  # not a pytest test class, despite the name


class ScenarioError(TestudoError, ValueError):
    """A scenario file that cannot be used: `file: key: problem`."""


class MessageError(TestudoError, ValueError):
    """A payload that is not a valid testudo message (testudo.model.messages names the field)."""


class MalformedMessageError(MessageError):
    """Bytes that are not JSON at all."""


class InvalidMessageError(MessageError):
    """JSON of the wrong shape: a missing, unknown or mistyped field."""


class CommandError(TestudoError, ValueError):
    """A live command (attack or clock) that cannot be applied."""


class EndpointError(TestudoError):
    """A Zenoh endpoint, config or credential that cannot be used, or a peer that never came."""


class RunFileError(TestudoError):
    """A recorded run (MCAP) that cannot be read or holds no testudo run."""


class ControllerError(TestudoError):
    """A controller (testudo.model.controller) that failed while running: it raised, or returned a
    wrong shape or a non-finite value. `Class: agent i, step k: problem`."""


class AttackerError(TestudoError):
    """A plug-in attacker (testudo.model.attacker) that failed while running: it raised, or
    returned an action of the wrong shape. `Class (model): step k: problem`."""


class ArgumentError(TestudoError, ValueError):
    """An argument of a library function (testudo.simulate, ...) that makes no sense:
    `name: problem`, in Python's spelling (`runs=1`); the CLI respells it as its flags."""


class CoverageError(TestudoError, ValueError):
    """A method asked of a scenario it does not cover (the exact attacked growth of
    testudo.agents.robust_design, the exact floor of a sweep cell): `what: why`. The library
    catches this one alone to name the argument that asked for the method."""


class StudyError(TestudoError):
    """A task of a study (a sweep cell, a chunk of Monte Carlo runs, a design candidate) that
    failed on its worker twice: `study: task NAME failed twice: error`."""


class HostsError(TestudoError):
    """A host network (`run --hosts`) that cannot be made or changed: no privilege, a subnet
    already in use, a host that is not the run's, an `ip` or `tc` command that failed."""
