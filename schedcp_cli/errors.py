"""One exception type for every user-facing failure: the CLI prints its message on one line and exits non-zero."""

from __future__ import annotations


class SchedcpError(Exception):
    """A problem the user can fix (bad input, missing or stale artifact). The message names the file or option."""

    exit_code = 2

    def __init__(self, message: str, *, hint: str | None = None):
        self.message = message
        self.hint = hint
        super().__init__(message if hint is None else f"{message} ({hint})")

    def __str__(self) -> str:  # one line, always
        text = self.message if self.hint is None else f"{self.message}; {self.hint}"
        return " ".join(text.split())


class DataError(SchedcpError):
    """A dataset file is missing, malformed or inconsistent."""


class CacheError(SchedcpError):
    """A cached artifact is missing, stale, corrupt or from another schema version."""
