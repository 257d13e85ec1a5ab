"""How much memory a job may use: refuse sizes the machine cannot hold before any work.

A job that would need more memory than the machine has otherwise runs for minutes and ends in
``MemoryError``, ``std::bad_alloc`` or the kernel's out-of-memory kill. Each job estimates its
own need (a per-item byte count measured once, see the callers) and calls
:func:`require_memory` before it allocates anything large.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from plant.errors import ConfigError

__all__ = [
    "MEMORY_FRACTION",
    "available_memory_bytes",
    "format_bytes",
    "require_memory",
]

MEMORY_FRACTION = 0.8
"""Share of the available memory one job may plan to use (the rest: the interpreter, the
libraries, other processes, and the slack an estimate needs)."""

MEMINFO = Path("/proc/meminfo")
CGROUP_MEMORY_MAX = Path("/sys/fs/cgroup/memory.max")
CGROUP_MEMORY_CURRENT = Path("/sys/fs/cgroup/memory.current")


def _meminfo_available() -> int | None:
    """MemAvailable of /proc/meminfo [bytes], or None where there is none."""
    try:
        for line in MEMINFO.read_text(encoding="ascii").splitlines():
            key, _, value = line.partition(":")
            if key == "MemAvailable":
                return int(value.split()[0]) * 1024  # the file says kB: KiB
    except (OSError, ValueError, IndexError, UnicodeDecodeError):
        return None
    return None


def _cgroup_available() -> int | None:
    """The cgroup v2 limit minus the cgroup's usage [bytes]; None without a limit ("max")."""
    try:
        limit = CGROUP_MEMORY_MAX.read_text(encoding="ascii").strip()
        if limit == "max":
            return None
        used = CGROUP_MEMORY_CURRENT.read_text(encoding="ascii").strip()
        return max(0, int(limit) - int(used))
    except (OSError, ValueError, UnicodeDecodeError):
        return None


def _sysconf_available() -> int | None:
    """Free physical pages times the page size (POSIX systems without /proc) [bytes]."""
    try:
        pages = os.sysconf("SC_AVPHYS_PAGES")
        size = os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None
    return pages * size if pages > 0 and size > 0 else None


def available_memory_bytes() -> int:
    """Memory a new allocation can get without swapping or an out-of-memory kill [bytes].

    MemAvailable of ``/proc/meminfo``, lowered to what the cgroup v2 limit
    (``/sys/fs/cgroup/memory.max``, minus ``memory.current``) leaves when that is lower; where
    neither exists, the free physical pages (``os.sysconf``). Without any of them (an exotic
    system) it returns a large number, so the check never refuses what it cannot judge.
    """
    candidates = [v for v in (_meminfo_available(), _cgroup_available()) if v is not None]
    if not candidates:
        fallback = _sysconf_available()
        return fallback if fallback is not None else 2**62
    return min(candidates)


def format_bytes(n_bytes: float) -> str:
    """``n_bytes`` in binary units with three significant digits ("67.1 GiB", "512 KiB")."""
    if not math.isfinite(n_bytes):
        return f"{n_bytes} bytes"
    if abs(n_bytes) < 1024:
        return f"{n_bytes:.0f} bytes"
    power = min(int(math.log(abs(n_bytes), 1024)), len(_UNITS))
    value = n_bytes / 1024**power
    return (
        f"{value:.3g} {_UNITS[power - 1]}"
        if abs(value) < 999.5
        else f"{value:.0f} {_UNITS[power - 1]}"
    )


_UNITS = ("KiB", "MiB", "GiB", "TiB", "PiB", "EiB")


def require_memory(field: str, n_bytes: float, what: str) -> None:
    """Refuse a job whose estimated memory ``n_bytes`` exceeds :data:`MEMORY_FRACTION` of
    :func:`available_memory_bytes`.

    Parameters
    ----------
    field : str
        The field whose size drives the estimate (``"samples"``, ``"tune.scenarios"``,
        ``"dt"``): the message starts with it.
    n_bytes : float
        The job's estimate [bytes]; non-finite (an overflowing product) is refused too.
    what : str
        What the memory is for ("1000000000 Monte Carlo samples").

    Raises
    ------
    ConfigError
        ``"field: needs about 67.1 GiB for what, but only 21.3 GiB is available"``.
    """
    available = available_memory_bytes()
    if not math.isfinite(n_bytes) or n_bytes > MEMORY_FRACTION * available:
        raise ConfigError(
            f"{field}: needs about {format_bytes(n_bytes)} for {what}, "
            f"but only {format_bytes(available)} is available"
        )
