"""Typed errors. The CLI turns each into one message and exit status 2."""

from __future__ import annotations

from pathlib import Path


class EvoslamError(Exception):
    """Base of every error evoslam reports to the user (no traceback)."""


class InputError(EvoslamError):
    """Bad input: a file, line or value that cannot be used.

    ``str(err)`` is ``"FILE:LINE: message"`` when both are known.
    """

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.message = message
        self.path = None if path is None else str(path)
        self.line = line
        where = ""
        if self.path is not None:
            where = self.path if line is None else f"{self.path}:{line}"
            where += ": "
        super().__init__(where + message)


class InputWarning(UserWarning):
    """Bad input that evoslam works around (a partial last line, a truncated .gz): the result
    is correct for the rest of the input. The CLI prints it as ``warning: ...``."""


class ConfigError(EvoslamError):
    """An invalid setting; the message names the key."""
