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


def worker_result(future, what: str):
    """``future.result()``, with a worker that died (killed, out of memory, a plug-in that called ``os._exit``) as a
    one-line error naming ``what`` instead of the pool's BrokenProcessPool traceback; the stage has written nothing
    of that part."""
    from concurrent.futures.process import BrokenProcessPool

    from ..errors import SchedcpError

    try:
        return future.result()
    except BrokenProcessPool:
        raise SchedcpError(f"{what}: a worker process ended abruptly (killed, out of memory, or a plug-in that ended "
                           "the process) before returning its part; nothing of it was written",
                           hint="rerun with --workers 1 to see the failure in this process") from None
