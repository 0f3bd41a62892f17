"""The entry point of A3C worker processes, kept light on purpose.

A spawned worker imports the module of its target first, before it unpickles the target's
arguments (which import torch, torchrl and the env's packages: seconds on a busy machine). So
this module, which imports only the standard library, binds the worker's life to its
parent's as soon as the worker starts: on Linux the kernel then kills the worker when the
parent dies (``PR_SET_PDEATHSIG``), even by SIGKILL, instead of leaving it running as an
orphan. The parent names itself in ``MICROTRAFFIC_A3C_PARENT``; a process whose parent is
someone else (a worker's own subprocesses, which inherit the variable) is left alone. Where
the binding is not possible, the worker still notices a dead parent at the end of a segment.
"""

from __future__ import annotations

import os
import signal
from typing import Any

PARENT_ENV = "MICROTRAFFIC_A3C_PARENT"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process holds the pid: ours is gone
        return False
    return True


def bind_to_parent() -> bool:
    """Ask the kernel to kill this process when its parent dies; ``False`` where it cannot.

    A trainer's child whose trainer died before this ran (while Python was starting) exits
    at once instead of becoming an orphan.
    """
    named = os.environ.get(PARENT_ENV)
    if named is None:
        return False
    if named != str(os.getppid()):
        if not _alive(int(named)):
            os._exit(1)  # orphaned during start-up (or a dead trainer's grandchild)
        return False  # a worker's own subprocess: its parent is alive and decides
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        bound = libc.prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):  # not Linux
        return False
    if named != str(os.getppid()):  # the parent died between the check and the binding
        os._exit(1)
    return bound


bind_to_parent()


def run_worker(*args: Any) -> None:
    """The worker process's target: :func:`microtraffic.a3c.worker.run_worker`."""
    from microtraffic.a3c.worker import run_worker as run

    run(*args)
