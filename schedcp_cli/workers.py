"""Worker processes that never outlive the command that started them.

A process pool's workers keep computing when their parent is killed with SIGKILL (nothing runs in the parent to stop
them). :func:`exit_with_parent`, the pool's initializer, starts a watcher thread in each worker that ends the worker
as soon as its parent is gone.
"""

from __future__ import annotations

import os
import threading
import time

POLL_S = 0.5


def _watch(parent_pid: int) -> None:
    while True:
        time.sleep(POLL_S)
        if os.getppid() != parent_pid:  # re-parented: the command that started this worker is gone
            os._exit(1)


def exit_with_parent(parent_pid: int) -> None:
    """Pool initializer: end this worker within half a second of its parent's death, however the parent died."""
    threading.Thread(target=_watch, args=(parent_pid,), daemon=True, name="exit-with-parent").start()


def worker_result(future, what: str, hint: str | None = None):
    """``future.result()``, with a worker that died (killed, out of memory, a plug-in that called ``os._exit``) as a
    one-line error naming ``what`` instead of the pool's BrokenProcessPool traceback; the stage has written nothing
    of that part."""
    from concurrent.futures.process import BrokenProcessPool

    from .errors import SchedcpError

    try:
        return future.result()
    except BrokenProcessPool:
        raise SchedcpError(f"{what}: a worker process ended abruptly (killed, out of memory, or a plug-in that ended "
                           "the process) before returning its part; nothing of it was written",
                           hint=hint or "rerun with --workers 1 to see the failure in this process") from None


END_GRACE_S = 2.0


def end_pool(pool) -> None:
    """Shut a process pool down without waiting on what its workers may have left running (a plug-in's non-daemon
    thread keeps a worker from exiting): cancel what has not started, give the workers ``END_GRACE_S`` to exit, then
    terminate those still alive."""
    processes = list(getattr(pool, "_processes", {}).values())  # (private, stable since Python 3.2)
    pool.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + END_GRACE_S
    for p in processes:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.terminate()
            p.join(1.0)
