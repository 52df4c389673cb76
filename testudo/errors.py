"""Errors that are the user's to fix: the CLI prints them as one line and exits with status 2."""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user (a flag, a file, an endpoint); the message is one line."""
