"""The front end's own error: a command-line flag, or a combination of flags, that makes no
sense. The library below raises its own errors (testudo.model.errors); this one belongs to the
`testudo` command alone (tests/test_layers.py checks that no lower layer raises it)."""

from __future__ import annotations

from testudo.model.errors import TestudoError


class UsageError(TestudoError):
    """A command-line flag or combination of flags that makes no sense: `--flag: problem`."""
