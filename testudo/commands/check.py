"""`testudo check` and `testudo design` (being built)."""

from testudo.commands._todo import not_yet


def check() -> int:
    """Theorem 1 for a scenario."""
    return not_yet("check")


def design() -> int:
    """Gains that satisfy Theorem 1."""
    return not_yet("design")
