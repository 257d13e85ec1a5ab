"""The simulated board's amplifier output and watchdog, outside the controlling process.

A real HIL board keeps its last analog output when the program that drives it dies; its
watchdog is what brings the motor to 0 V: armed with a timeout, reloaded by every write, it
sets the outputs to their expiration state (0 V) once the program stops reloading it. To
show that a killed ``cltune rig`` leaves the simulated motor at 0 V too, the simulated board
keeps its output in a small shared file (:class:`BoardState`, a memory map) and a separate
watchdog process (:func:`watch`, ``python -m plant.sim_board FILE``) enforces the timeout on
it, exactly as the board would: the process that wrote the voltage is not needed for it.

The file holds one record (:data:`RECORD`, little endian). The controlling process writes
the first four fields, the watchdog process only the last, so neither can undo the other's
word (there is no compare-and-swap between processes here):

- ``commanded_V``: the last voltage written [V];
- ``last_reload``: ``time.monotonic()`` of the last write [s] (CLOCK_MONOTONIC is system
  wide, so both processes read the same clock);
- ``timeout_s``: the watchdog timeout [s] (0 = not armed);
- ``state``: :data:`RUNNING` or :data:`STOPPED` (closed cleanly at 0 V);
- ``expired``: 1 once the watchdog fired. From then on the amplifier sees 0 V whatever is
  written (:attr:`BoardSnapshot.output_V`), as a board holds its expiration state.
"""

from __future__ import annotations

import mmap
import os
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "EXPIRED",
    "RECORD",
    "RUNNING",
    "STOPPED",
    "BoardSnapshot",
    "BoardState",
    "read_board_file",
    "start_watchdog_process",
    "watch",
]

RECORD = struct.Struct("<dddii")
"""commanded_V, last_reload, timeout_s, state, expired."""
_WRITER = struct.Struct("<dddi")
"""The fields the controlling process writes (the first four)."""
_FLAG = struct.Struct("<i")
"""The field the watchdog process writes (``expired``), after them."""
RUNNING, EXPIRED, STOPPED = 0, 1, 2
STATE_NAMES = {RUNNING: "running", EXPIRED: "expired", STOPPED: "stopped"}

POLL_S = 0.5e-3
"""How often the watchdog process looks at the record [s]."""


@dataclass(frozen=True)
class BoardSnapshot:
    """One reading of the board file (see the module docstring for the fields)."""

    commanded_V: float
    last_reload: float
    timeout_s: float
    state: int
    expired: int

    @property
    def output_V(self) -> float:
        """What the amplifier sees [V]: 0 once the watchdog fired or the board stopped."""
        return 0.0 if self.expired or self.state == STOPPED else self.commanded_V

    @property
    def state_name(self) -> str:
        """``running``, ``expired`` or ``stopped``."""
        if self.expired:
            return STATE_NAMES[EXPIRED]
        return STATE_NAMES.get(self.state, f"unknown ({self.state})")


class BoardState:
    """The shared record of the simulated board, created (or reset) at ``path``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._timeout_s = 0.0
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.write(fd, RECORD.pack(0.0, time.monotonic(), 0.0, STOPPED, 0))
            self._map = mmap.mmap(fd, RECORD.size)
        finally:
            os.close(fd)

    def arm(self, timeout_s: float) -> None:
        """Start the watchdog at 0 V with ``timeout_s``."""
        self._timeout_s = float(timeout_s)
        _FLAG.pack_into(self._map, _WRITER.size, 0)
        _WRITER.pack_into(self._map, 0, 0.0, time.monotonic(), self._timeout_s, RUNNING)

    def write(self, volts: float) -> bool:
        """Put ``volts`` on the amplifier and reload the watchdog; False once the watchdog
        has expired (the amplifier then stays at 0 V, whatever is written)."""
        _WRITER.pack_into(self._map, 0, float(volts), time.monotonic(), self._timeout_s, RUNNING)
        return not self.snapshot().expired

    def stop(self) -> None:
        """0 V, watchdog stopped (a clean close); the watchdog process then exits."""
        _WRITER.pack_into(self._map, 0, 0.0, time.monotonic(), 0.0, STOPPED)
        self._map.flush()

    def snapshot(self) -> BoardSnapshot:
        """The record now."""
        return BoardSnapshot(*RECORD.unpack_from(self._map, 0))

    def close(self) -> None:
        """Release the memory map (the file stays, with its last record)."""
        self._map.close()


def read_board_file(path: str | Path) -> BoardSnapshot:
    """The record of a board file (for tests and for anyone checking a killed run)."""
    data = Path(path).read_bytes()[: RECORD.size]
    return BoardSnapshot(*RECORD.unpack(data))


def watch(path: str | Path, *, max_life_s: float = 24 * 3600.0) -> int:
    """Enforce the watchdog of the board file at ``path`` until it is stopped or expires.

    Every :data:`POLL_S`: a ``stopped`` record ends the watch; a ``running`` one whose last
    reload is older than its timeout gets 0 V and ``expired`` (what the board's watchdog
    does), and the watch ends. Returns the final state.
    """
    fd = os.open(path, os.O_RDWR)
    try:
        m = mmap.mmap(fd, RECORD.size)
    finally:
        os.close(fd)
    t_end = time.monotonic() + max_life_s
    try:
        while (now := time.monotonic()) < t_end:
            # `now` is taken before the record is read: if this process is held up between
            # the two, the reload it reads can only be newer, never falsely old.
            _, last, timeout, state = _WRITER.unpack_from(m, 0)
            if state != RUNNING:
                return state
            if timeout > 0 and now - last > timeout:
                _FLAG.pack_into(m, _WRITER.size, 1)
                m.flush()
                return EXPIRED
            time.sleep(POLL_S)
        return RUNNING
    finally:
        m.close()


def start_watchdog_process(path: str | Path) -> subprocess.Popen[bytes]:
    """Start :func:`watch` on ``path`` in its own process and session (a Ctrl-C or a kill of
    the controlling process does not reach it).

    This file is run as a script in isolated mode (``python -I -S .../sim_board.py FILE``): it
    needs only the standard library, so the watchdog is up in tens of milliseconds instead of
    the seconds that importing ``plant`` (CasADi) takes.
    """
    return subprocess.Popen(
        [sys.executable, "-I", "-S", str(Path(__file__).resolve()), str(path)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


if __name__ == "__main__":  # pragma: no cover - run by start_watchdog_process
    sys.exit(0 if watch(sys.argv[1]) in (STOPPED, EXPIRED) else 1)
