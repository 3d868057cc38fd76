"""One writer per artifact: an advisory lock (``fcntl.flock``) per artifact being written.

A stage takes the lock of what it writes (the frames cache, the detector and features, an agent's seed folder, an
evaluation's results, ...) before it reads anything it will overwrite. A second run of the same target fails at
once with a one-line error naming the run that holds it, or, with ``wait=True`` (``--wait``), waits for it.

Locks live in ``cache/<dataset>/.locks/<artifact>.lock``; each holds the pid, host and command of its holder. The
kernel releases a lock when its holder exits, however it exits, so a killed run never leaves a lock behind (the file
stays; only a held ``flock`` counts). Taking a lock the same process already holds is a no-op, so a stage that calls
another (``schedcp demo``) may take both.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

from .errors import SchedcpError
from .io import check_no_links, remove_stale_temporaries, writing_in

LOCK_DIR = ".locks"


class LockedError(SchedcpError):
    """Another run is writing the same artifact."""


_held: dict[str, int] = {}  # lock path -> depth, in this process


def lock_path(dataset_dir: Path, artifact: str) -> Path:
    """``<dataset>/.locks/<artifact>.lock``; ``artifact`` is a name such as ``agent-schedcp-seed_0``."""
    return Path(dataset_dir) / LOCK_DIR / f"{artifact}.lock"


def _holder(fd: int) -> str:
    """Who holds the lock, from the record its holder writes right after taking it (read again for up to half a
    second while it is still empty: the holder may have taken the lock an instant ago)."""
    import time

    raw = ""
    for _ in range(50):
        try:
            raw = os.pread(fd, 4096, 0).decode("utf-8", "replace")
        except OSError:
            return "pid unknown"
        if raw.strip():
            break
        time.sleep(0.01)
    try:
        rec = json.loads(raw)
        pid = rec.get("pid")
        host = rec.get("host")
        where = f" on {host}" if host and host != socket.gethostname() else ""
        return f"pid {pid}{where}" if pid is not None else "pid unknown"
    except (OSError, ValueError, AttributeError):
        return "pid unknown"


def _own_lock_file(path: Path) -> int:
    """Replace a lock file shared with another cache by a hard link with one of this cache's own (a new inode)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.new")
    fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o666)
    os.replace(tmp, path)  # the other cache keeps the old inode; this one gets its own
    return fd


@contextlib.contextmanager
def artifact_lock(dataset_dir: str | os.PathLike, artifact: str, what: str, *, wait: bool = False,
                  on_wait: Callable[[str], None] | None = None, create: bool = False) -> Iterator[Path]:
    """Hold the lock of ``artifact`` under ``dataset_dir`` while the block runs; ``what`` names it in messages
    (e.g. the folder being written). Raises :class:`LockedError` when another run holds it and ``wait`` is False.
    A missing dataset folder is created only with ``create`` (the stage that makes it); without, nothing is locked
    (the stage fails on its missing inputs with its own message). Stale temporaries (of runs that were killed)
    anywhere in the dataset folder are removed once the lock is held."""
    if not create and not Path(dataset_dir).is_dir():
        yield lock_path(Path(dataset_dir), artifact)
        return
    path = lock_path(Path(dataset_dir), artifact)
    check_no_links(path, dataset_dir)  # a lock file (or .locks) that is a link would be truncated where it points
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SchedcpError(f"{path.parent}: cannot create the lock folder ({exc.strerror})",
                           hint="is the cache folder writable?") from None
    key = str(path.resolve())
    if key in _held:  # this process holds it already (a stage called from another)
        _held[key] += 1
        try:
            yield path
        finally:
            _held[key] -= 1
        return
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o666)
    except OSError as exc:
        if exc.errno == errno.ELOOP:  # made a link since the check above
            check_no_links(path, dataset_dir)
        raise SchedcpError(f"{path}: cannot create the lock file ({exc.strerror})",
                           hint="is the cache folder writable?") from None
    if os.fstat(fd).st_nlink > 1:  # a hard-linked copy of the cache (cp -al) would share this lock with the other
        os.close(fd)
        fd = _own_lock_file(path)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            if not wait:
                raise LockedError(f"{what}: another schedcp run ({holder}) is writing it",
                                  hint="wait for it to finish, or rerun with --wait") from None
            if on_wait is not None:
                on_wait(f"waiting for the schedcp run ({holder}) writing {what} ...")
            fcntl.flock(fd, fcntl.LOCK_EX)
        os.ftruncate(fd, 0)
        rec = {"pid": os.getpid(), "host": socket.gethostname(), "argv": sys.argv[:8]}
        os.pwrite(fd, json.dumps(rec).encode(), 0)
        _held[key] = 1
        try:
            remove_stale_temporaries(dataset_dir)
            with writing_in(dataset_dir):  # no write of this stage goes through a link below the dataset folder
                yield path
        finally:
            del _held[key]
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # releases the flock


def busy_holder(dataset_dir: str | os.PathLike, artifact: str) -> str | None:
    """Who is writing ``artifact`` right now (its lock held by another process), or None: for a reader that must not
    read a half-rewritten artifact (``schedcp eval`` of an agent being trained). Takes nothing and writes nothing."""
    path = lock_path(Path(dataset_dir), artifact)
    if str(path.resolve()) in _held or not path.is_file():
        return None
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _holder(fd)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)
