"""Signal handlers for a block, in a module that imports nothing heavy.

The command line (:func:`tuner.cli.main`, every command) and the rig's paced loop
(:func:`tuner.hardware.loop.stop_signals`) install their handlers with
:func:`handling_signals`; it lives here so that a command's start (and a refusal of bad
input) does not load the rig's models.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

__all__ = ["STOP_SIGNALS", "handling_signals"]

STOP_SIGNALS: tuple[int, ...] = tuple(
    getattr(signal, name)
    for name in ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT")
    if hasattr(signal, name)
)
"""Signals that end any command as Ctrl-C does (exit 130, files written atomically stay whole,
the JIT folder is removed), also when the process was started with SIGINT ignored (``cltune
tune &`` from a script); a rig run records them and stops at 0 V instead
(:func:`tuner.hardware.loop.stop_signals`)."""


@contextlib.contextmanager
def handling_signals(
    signals: tuple[int, ...], handler: Callable[[int, Any], None]
) -> Iterator[None]:
    """``handler`` handles ``signals`` until the block ends, then the previous handlers are
    back (main thread only: elsewhere Python takes no signals, and nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, handler) for s in signals}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
