"""`testudo bench` (not built yet)."""

from testudo.commands._todo import not_yet


def bench() -> int:
    """Measure testudo's speed."""
    return not_yet("bench")
