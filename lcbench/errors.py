"""The errors every layer shares, and the one way an error becomes one line for a user."""

from __future__ import annotations


class ConfigError(ValueError):
    """A bad configuration value; its message is one line naming the key."""


def first_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message, or its type when it has none."""
    for line in str(exc).strip().splitlines():
        if line.strip():
            return line.strip()
    return type(exc).__name__
