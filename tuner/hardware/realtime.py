"""A real-time priority for the rig loop, where the operating system permits it.

:func:`raise_priority` asks for the ``SCHED_FIFO`` scheduling policy
(``os.sched_setscheduler``) and locks the process's memory (``mlockall(MCL_CURRENT |
MCL_FUTURE)`` through libc, so no page fault stalls the loop); each is tried on its own and
neither ever raises: what happened goes into the log header. :func:`restore_priority` puts
the previous policy back and unlocks the memory. Both need a privilege (root, or
``CAP_SYS_NICE`` and ``CAP_IPC_LOCK`` / a large enough ``ulimit -l``); without it they report
the error, e.g. ``"PermissionError: [Errno 1] Operation not permitted"``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
import sys
from typing import Any

__all__ = ["raise_priority", "restore_priority"]

MCL_CURRENT = 1
"""mlockall flag: lock the pages mapped now (Linux, asm-generic/mman.h)."""

MCL_FUTURE = 2
"""mlockall flag: lock the pages mapped from now on (Linux, asm-generic/mman.h)."""

_GENERIC_MCL_MACHINES = ("x86_64", "amd64", "i386", "i686", "aarch64", "arm64", "riscv64")
"""Machines whose Linux kernel uses the asm-generic MCL_* values above (others, e.g. PowerPC,
SPARC and Alpha, define their own, so memory is not locked there)."""


def raise_priority(priority: int = 80) -> dict[str, Any]:
    """Ask for SCHED_FIFO at ``priority`` and lock the memory, each independently.

    Parameters
    ----------
    priority : int
        SCHED_FIFO priority, 1 (lowest) to 99 (default 80, as ``chrt -f 80``).

    Returns
    -------
    dict
        For the log header and for :func:`restore_priority`: ``sched_fifo`` (bool),
        ``sched_fifo_priority``, ``sched_fifo_error`` (``"ExceptionType: message"`` or
        None), ``memory_locked`` (bool), ``memory_lock_error`` (str or None) and the policy
        and priority before (``previous_policy``, ``previous_priority``; None where the
        platform has no ``os.sched_getscheduler``).
    """
    result: dict[str, Any] = {
        "sched_fifo": False,
        "sched_fifo_priority": priority,
        "sched_fifo_error": None,
        "memory_locked": False,
        "memory_lock_error": None,
        "previous_policy": None,
        "previous_priority": None,
    }
    try:
        result["previous_policy"] = os.sched_getscheduler(0)
        result["previous_priority"] = os.sched_getparam(0).sched_priority
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        result["sched_fifo"] = True
    except (AttributeError, OSError, ValueError, TypeError, OverflowError) as exc:
        result["sched_fifo_error"] = _describe(exc)
    result["memory_lock_error"] = _memory_call("mlockall", MCL_CURRENT | MCL_FUTURE)
    result["memory_locked"] = result["memory_lock_error"] is None
    return result


def restore_priority(saved: dict[str, Any]) -> dict[str, Any]:
    """Undo :func:`raise_priority`: the previous policy back, the memory unlocked.

    Only what ``saved`` (the dict :func:`raise_priority` returned) records as done is undone.
    Never raises.

    Returns
    -------
    dict
        ``sched_restored`` and ``memory_unlocked`` (bool; False also when there was nothing
        to undo) with ``sched_restore_error`` and ``memory_unlock_error`` (str or None).
    """
    result: dict[str, Any] = {
        "sched_restored": False,
        "sched_restore_error": None,
        "memory_unlocked": False,
        "memory_unlock_error": None,
    }
    if saved.get("sched_fifo"):
        try:
            previous = os.sched_param(saved["previous_priority"])
            os.sched_setscheduler(0, saved["previous_policy"], previous)
            result["sched_restored"] = True
        except (AttributeError, KeyError, OSError, ValueError, TypeError, OverflowError) as exc:
            result["sched_restore_error"] = _describe(exc)
    if saved.get("memory_locked"):
        result["memory_unlock_error"] = _memory_call("munlockall")
        result["memory_unlocked"] = result["memory_unlock_error"] is None
    return result


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def _libc() -> Any:
    """The C library, with errno kept for ctypes.get_errno."""
    return ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)


def _memory_call(name: str, *args: int) -> str | None:
    """Call libc ``mlockall(flags)`` / ``munlockall()``; None on success, else the error."""
    if not sys.platform.startswith("linux"):
        return f"not attempted: {name} is only called on Linux (this is {sys.platform})"
    if platform.machine().lower() not in _GENERIC_MCL_MACHINES:
        return f"not attempted: the MCL_* values of {platform.machine()} are not known here"
    try:
        function = getattr(_libc(), name)
    except (AttributeError, OSError) as exc:
        return _describe(exc)
    if function(*args) == 0:
        return None
    errno = ctypes.get_errno()
    return _describe(OSError(errno, os.strerror(errno)))
