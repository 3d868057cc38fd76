"""Helpers shared by several test modules: one-line error checks, and `schedcp` run as a subprocess that stops at a
chosen call of a chosen function until the test lets it go on (or kills it), so that a kill, a signal or a second
run lands at a moment the test chose instead of after a guessed delay."""

from __future__ import annotations

import os
import select
import shutil
import subprocess
import sys
import threading
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCHEDCP = [sys.executable, "-c", "from schedcp_cli.cli import main; main()"]


def env(**extra: str) -> dict[str, str]:
    """The environment `schedcp` subprocesses run in (the checkout first on the path, fixed hash seed, wide)."""
    return dict(os.environ, PYTHONPATH=str(REPO), PYTHONHASHSEED="0", COLUMNS="200", **extra)


def copy_pipeline(src: Path, dst: Path) -> Path:
    """A private copy of a cache root (its lock files aside): what a test may change."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".locks"))
    return dst


def one_line_error(r, *needles: str, code: int = 2) -> str:
    """A failed CliRunner result as a user must see it: exit code ``code`` (2, bad input), no traceback, no escaped
    exception, exactly one `error:` line, every needle in the (unwrapped) output; returns the error line."""
    assert r.exit_code == code, (r.exit_code, r.output)
    assert "Traceback" not in r.output, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    lines = [ln for ln in r.output.splitlines() if "error:" in ln]
    assert len(lines) == 1, r.output
    text = " ".join(r.output.split())
    for n in needles:
        assert n in text, (n, r.output)
    return lines[0]


# The child: wraps ``module:Owner.attr`` so that its ``nth`` call (counted from 1) stops the process until a line
# arrives on stdin; the stop is announced on a pipe of its own (stdout and stderr stay the command's). ``mode``:
# "before" (the call has not run), "after" (it has returned) or "inside" (a context manager, such as an atomic write:
# its body has run, it has not exited).
_BOOT = r'''
import contextlib, importlib, os, sys

def _install(spec, nth, mode, fd):
    module, _, attr = spec.partition(":")
    owner = importlib.import_module(module)
    *path, name = attr.split(".")
    for part in path:
        owner = getattr(owner, part)
    real = getattr(owner, name)
    calls = [0]

    def pause(k):
        os.write(fd, f"paused at call {k} of {spec} ({mode})\n".encode())
        sys.stdin.readline()

    if mode == "inside":
        @contextlib.contextmanager
        def wrapper(*a, **kw):
            calls[0] += 1
            k = calls[0]
            with real(*a, **kw) as value:
                yield value
                if k == nth:
                    pause(k)
    else:
        def wrapper(*a, **kw):
            calls[0] += 1
            k = calls[0]
            if mode == "before" and k == nth:
                pause(k)
            out = real(*a, **kw)
            if mode == "after" and k == nth:
                pause(k)
            return out
    setattr(owner, name, wrapper)

_spec, _nth, _mode = os.environ.pop("SCHEDCP_TEST_PAUSE").split("|")
_install(_spec, int(_nth), _mode, int(os.environ.pop("SCHEDCP_TEST_PAUSE_FD")))
from schedcp_cli.cli import main
main()
'''


class PausedRun:
    """``schedcp *args`` in a subprocess that stops at the ``nth`` call of ``target`` (``"module:Owner.attr"``).

    ``wait_paused()`` blocks until it has stopped there (False if it ended first); then the test acts (kills it,
    signals it, starts another run, looks at the disk) and ``release()`` lets it go on. stdout and stderr go to files
    (``out_path``, ``err_path``), so that a chatty command never blocks on a full pipe."""

    def __init__(self, args: list[str], target: str, nth: int = 1, mode: str = "before", *, workdir: Path,
                 tag: str = "run"):
        assert mode in ("before", "after", "inside"), mode
        self.target, self.nth = target, nth
        workdir.mkdir(parents=True, exist_ok=True)
        self.out_path, self.err_path = workdir / f"{tag}.out", workdir / f"{tag}.err"
        read_fd, write_fd = os.pipe()
        with open(self.out_path, "wb") as out, open(self.err_path, "wb") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", _BOOT, *args], cwd=REPO, stdin=subprocess.PIPE, stdout=out, stderr=err,
                pass_fds=(write_fd,),
                env=env(SCHEDCP_TEST_PAUSE=f"{target}|{nth}|{mode}", SCHEDCP_TEST_PAUSE_FD=str(write_fd)))
        os.close(write_fd)  # the child holds the only write end: it closes when the child ends
        self._pause_fd = read_fd
        self.paused = False

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_paused(self, timeout: float = 300.0) -> bool:
        """Block until the child stops at its call (True) or ends without reaching it (False)."""
        ready, _, _ = select.select([self._pause_fd], [], [], timeout)
        assert ready, f"`schedcp` neither stopped at call {self.nth} of {self.target} nor ended in {timeout} s"
        self.paused = bool(os.read(self._pause_fd, 4096))
        return self.paused

    def release(self) -> None:
        """Let the stopped child go on."""
        self.proc.stdin.write(b"\n")
        self.proc.stdin.flush()

    def send_signal(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def finish(self, timeout: float = 300.0) -> tuple[int, str, str]:
        """Wait for the child to end; (return code, stdout, stderr)."""
        try:
            self.proc.stdin.close()
        except BrokenPipeError:
            pass
        self.proc.wait(timeout=timeout)
        os.close(self._pause_fd)
        return self.proc.returncode, self.out_path.read_text(errors="replace"), self.err_path.read_text(
            errors="replace")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()


def wait_for_line(proc: subprocess.Popen, needle: str, timeout: float = 120.0) -> list[str]:
    """Read ``proc.stderr`` (a text pipe) line by line, on a thread, until a line holds ``needle``; the lines read.
    The rest of the stream keeps being read (and kept in the returned list) so that the child never blocks on it."""
    lines: list[str] = []
    found = threading.Event()

    def pump() -> None:
        for line in proc.stderr:
            lines.append(line)
            if needle in line:
                found.set()
        found.set()  # the stream ended

    threading.Thread(target=pump, daemon=True).start()
    assert found.wait(timeout), f"no line with {needle!r} in {timeout} s: {''.join(lines)[-2000:]}"
    assert any(needle in ln for ln in lines), f"the stream ended without {needle!r}: {''.join(lines)[-2000:]}"
    return lines
