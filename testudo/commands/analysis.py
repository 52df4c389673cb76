"""`testudo analyze` and `testudo compare` (not built yet)."""

from testudo.commands._todo import not_yet


def analyze() -> int:
    """Analyse a run.mcap."""
    return not_yet("analyze")


def compare() -> int:
    """Compare runs."""
    return not_yet("compare")
