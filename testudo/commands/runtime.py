"""The multi-process runtime's subcommands (not built yet)."""

from testudo.commands._todo import not_yet


def run() -> int:
    """run."""
    return not_yet("run")


def router() -> int:
    """router."""
    return not_yet("router")


def agent() -> int:
    """agent."""
    return not_yet("agent")


def proxy() -> int:
    """proxy."""
    return not_yet("proxy")


def clock() -> int:
    """clock."""
    return not_yet("clock")


def record() -> int:
    """record."""
    return not_yet("record")


def attack() -> int:
    """attack."""
    return not_yet("attack")
