"""Placeholder raising for subcommands not built yet (each is replaced by its own module)."""

from testudo.errors import UserError


def not_yet(name: str) -> int:
    raise UserError(f"`testudo {name}` is not available in this build yet")
