"""One exception type for every user-facing failure: the CLI prints its message on one line and exits non-zero."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path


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


# What h5py and numpy raise on a truncated, corrupt or foreign HDF5 file.
READ_ERRORS = (OSError, KeyError, ValueError, TypeError, RuntimeError, IndexError)


def short_error(exc: BaseException) -> str:
    """``Type: message`` on one line, at most 160 characters of message."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:160]}" if text else type(exc).__name__


@contextlib.contextmanager
def cache_read_errors(path: Path, what: str, hint: str) -> Iterator[None]:
    """Turn any HDF5 read error inside the block into a one-line CacheError naming the file and ``what``."""
    try:
        yield
    except CacheError:
        raise
    except READ_ERRORS as exc:
        raise CacheError(f"{path}: cannot read {what} ({short_error(exc)}): the file is corrupt", hint=hint) from None
