"""`testudo dashboard` (not built yet)."""

from testudo.commands._todo import not_yet


def dashboard() -> int:
    """The live viser dashboard."""
    return not_yet("dashboard")
