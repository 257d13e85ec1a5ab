"""The simulated board's amplifier output and watchdog, outside the controlling process.

A real HIL board keeps its last analog output when the program that drives it dies; its
watchdog is what brings the motor to 0 V: armed with a timeout, reloaded by every write, it
sets the outputs to their expiration state (0 V) once the program stops reloading it. To
show that a killed ``cltune rig`` leaves the simulated motor at 0 V too, the simulated board
keeps its output in a small shared file (:class:`BoardState`, a memory map) and a separate
watchdog process (:func:`watch`, ``python -m plant.sim_board FILE``) enforces the timeout on
it, exactly as the board would: the process that wrote the voltage is not needed for it.

The file holds one record (:data:`RECORD`, little endian) after the 8-byte :data:`MAGIC`, by
which an existing board file is recognised (any other file at the path is refused, never
overwritten: :func:`check_board_file`). The controlling process writes the first five
fields and ``seq``, the watchdog process only ``expired``, so neither can undo the other's
word (there is no compare-and-swap between processes here):

- ``commanded_V``: the last voltage written [V];
- ``last_reload``: the board's time of the last write [s];
- ``timeout_s``: the watchdog timeout [s] (0 = not armed);
- ``board_now``: the board's time now [s], published by the controlling process at every
  read and write when the board runs on simulated time; NaN when its clock is the system's
  ``time.monotonic()`` (real time; CLOCK_MONOTONIC is system wide, so both processes read
  the same clock);
- ``state``: :data:`RUNNING` or :data:`STOPPED` (closed cleanly at 0 V);
- ``expired``: 1 once the watchdog fired. From then on the amplifier sees 0 V whatever is
  written (:attr:`BoardSnapshot.output_V`), as a board holds its expiration state;
- ``seq``: a write counter the controlling process makes odd before and even after every
  write (a sequence lock): the watchdog reads the record only when ``seq`` is even and the
  same before and after its read, so it never judges a half-written reload time.

The watchdog measures the timeout on the board's clock: in simulated time a slow
integration step (wall time) is no missed write, but a board clock that moves on by more
than the timeout without a write is. It also supervises the process that owns the board: when
that process is gone (killed), the watchdog sets 0 V at once, whatever the clock says (a
simulated clock stops with its process). The other way round, the rig checks at every write
that its watchdog process is alive (:class:`plant.rig.SimulatedRig`): a run whose watchdog
was killed stops at 0 V.
"""

from __future__ import annotations

import math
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
    "MAGIC",
    "RECORD",
    "RUNNING",
    "STOPPED",
    "BoardSnapshot",
    "BoardState",
    "check_board_file",
    "read_board_file",
    "start_watchdog_process",
    "watch",
]

MAGIC = b"CLTBOARD"
"""The first 8 bytes of a board file."""
RECORD = struct.Struct("<8sddddiiI")
"""MAGIC, commanded_V, last_reload, timeout_s, board_now, state, expired, seq."""
_WRITER = struct.Struct("<8sddddi")
"""The fields the controlling process writes (all but the last)."""
_FLAG = struct.Struct("<i")
"""The field the watchdog process writes (``expired``), after them."""
_SEQ = struct.Struct("<I")
_SEQ_OFFSET = _WRITER.size + _FLAG.size
"""The write counter (``seq``, last): odd while the controlling process is writing, so the
watchdog never acts on a half-written record (struct packs a double byte by byte: a reload
time read in the middle of a write can look tens of milliseconds old)."""
RUNNING, EXPIRED, STOPPED = 0, 1, 2
STATE_NAMES = {RUNNING: "running", EXPIRED: "expired", STOPPED: "stopped"}

POLL_S = 0.5e-3
"""How often the watchdog process looks at the record [s]."""


@dataclass(frozen=True)
class BoardSnapshot:
    """One reading of the board file (see the module docstring for the fields)."""

    magic: bytes
    commanded_V: float
    last_reload: float
    timeout_s: float
    board_now: float
    state: int
    expired: int
    seq: int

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


def check_board_file(path: str | Path, field: str = "board_file") -> Path:
    """Refuse a board-file path that is not new and not a board file (one that starts with
    :data:`MAGIC` and has the record's size), a link, or not a regular file: the board
    never truncates another file (a gains file named by mistake). Returns the path."""
    from plant._io import check_target  # not at the top: the watchdog script is stdlib only
    from plant.errors import ConfigError

    path = check_target(path, field)
    if path.exists():
        try:
            with open(path, "rb") as fh:
                head = fh.read(RECORD.size + 1)
        except OSError as exc:
            raise ConfigError(f"{field}: {path}: cannot read ({exc.strerror})") from None
        if len(head) != RECORD.size or not head.startswith(MAGIC):
            raise ConfigError(
                f"{field}: {path} exists and is not a board file (it would be overwritten); "
                "give a new path or an earlier run's board file"
            )
    return path


class BoardState:
    """The shared record of the simulated board, created (or reset) at ``path`` (a new path
    or a board file: :func:`check_board_file`).

    ``simulated_clock``: the board runs on the caller's simulated time, passed to
    :meth:`arm`, :meth:`tick` and :meth:`write` (default: ``time.monotonic()``).
    """

    def __init__(self, path: str | Path, *, simulated_clock: bool = False) -> None:
        from plant._io import open_for_writing

        self.path = check_board_file(path)
        self._timeout_s = 0.0
        self._seq = 0
        self._simulated = bool(simulated_clock)
        fd = open_for_writing(self.path)  # no link, no device; new or a board file
        try:
            os.write(fd, RECORD.pack(MAGIC, 0.0, 0.0, 0.0, math.nan, STOPPED, 0, 0))
            self._map = mmap.mmap(fd, RECORD.size)
        finally:
            os.close(fd)

    def _clock(self, now: float | None) -> tuple[float, float]:
        """(the time of a write, the published board time) for ``now``."""
        if not self._simulated:
            return time.monotonic(), math.nan
        t = float(now if now is not None else 0.0)
        return t, t

    def _begin(self) -> None:
        """Mark the record as being written (``seq`` odd)."""
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        _SEQ.pack_into(self._map, _SEQ_OFFSET, self._seq)

    def _end(self) -> None:
        """Mark the record as whole again (``seq`` even)."""
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        _SEQ.pack_into(self._map, _SEQ_OFFSET, self._seq)

    def _put(self, volts: float, now: float | None, timeout: float, state: int) -> None:
        t, board_now = self._clock(now)
        self._begin()
        _WRITER.pack_into(self._map, 0, MAGIC, float(volts), t, timeout, board_now, state)
        self._end()

    def arm(self, timeout_s: float, now: float | None = None) -> None:
        """Start the watchdog at 0 V with ``timeout_s`` (at board time ``now``)."""
        self._timeout_s = float(timeout_s)
        _FLAG.pack_into(self._map, _WRITER.size, 0)
        self._put(0.0, now, self._timeout_s, RUNNING)

    def tick(self, now: float) -> None:
        """Publish the board's simulated time ``now`` (no reload); nothing in real time."""
        if self._simulated:
            self._begin()
            struct.pack_into("<d", self._map, _BOARD_NOW_OFFSET, float(now))
            self._end()

    def write(self, volts: float, now: float | None = None) -> bool:
        """Put ``volts`` on the amplifier and reload the watchdog (at board time ``now``);
        False once the watchdog has expired (the amplifier then stays at 0 V, whatever is
        written)."""
        self._put(volts, now, self._timeout_s, RUNNING)
        return not self.snapshot().expired

    def stop(self) -> None:
        """0 V, watchdog stopped (a clean close); the watchdog process then exits."""
        self._begin()
        _WRITER.pack_into(self._map, 0, MAGIC, 0.0, 0.0, 0.0, math.nan, STOPPED)
        self._end()
        self._map.flush()

    def snapshot(self) -> BoardSnapshot:
        """The record now."""
        return BoardSnapshot(*RECORD.unpack_from(self._map, 0))

    def close(self) -> None:
        """Release the memory map (the file stays, with its last record)."""
        self._map.close()


_BOARD_NOW_OFFSET = 8 + 3 * 8
"""Where ``board_now`` sits in the record [bytes]."""


def read_board_file(path: str | Path) -> BoardSnapshot:
    """The record of a board file (for tests and for anyone checking a killed run)."""
    data = Path(path).read_bytes()[: RECORD.size]
    return BoardSnapshot(*RECORD.unpack(data))


def watch(path: str | Path, *, owner: int | None = None, max_life_s: float = 24 * 3600.0) -> int:
    """Enforce the watchdog of the board file at ``path`` until it is stopped or expires.

    Every :data:`POLL_S`: a ``stopped`` record ends the watch; a ``running`` one whose last
    reload is older than its timeout on the board's clock (``board_now``, or
    ``time.monotonic()`` when that is NaN), or whose ``owner`` process (this process's
    parent) is gone, gets 0 V and ``expired`` (what the board's watchdog does), and the watch
    ends. A record being written (``seq`` odd) is not read; it expires too when the owner is
    gone, or, in real time, when the write has been in progress for longer than the last
    whole record's timeout (a writer killed or stopped inside a write). Returns the final
    state.
    """
    fd = os.open(path, os.O_RDWR)
    try:
        m = mmap.mmap(fd, RECORD.size)
    finally:
        os.close(fd)
    t_end = time.monotonic() + max_life_s
    # a write in progress (seq odd) is not read; but a writer killed or stopped inside one
    # leaves seq odd for good, so: a dead owner expires the board whatever seq says, and in
    # real time a write in progress for longer than the last whole record's timeout is a
    # writer that stopped reloading (what the board's own watchdog would see)
    torn_seq, torn_since = None, 0.0
    timeout_known, real_time = 0.0, True
    try:
        while (now := time.monotonic()) < t_end:
            # `now` is taken before the record is read: if this process is held up between
            # the two, the reload it reads can only be newer, never falsely old.
            (seq,) = _SEQ.unpack_from(m, _SEQ_OFFSET)
            _, _, last, timeout, board_now, state = _WRITER.unpack_from(m, 0)
            orphaned = owner is not None and os.getppid() != owner
            if seq % 2 or _SEQ.unpack_from(m, _SEQ_OFFSET)[0] != seq:
                if seq != torn_seq:
                    torn_seq, torn_since = seq, now
                # the timeout of the last whole record, else the one read (torn at worst:
                # then too short, which errs towards 0 V)
                limit = timeout_known if timeout_known > 0 else timeout
                stuck = real_time and limit > 0 and now - torn_since > limit
                if orphaned or stuck:
                    return _expire(m)
                time.sleep(POLL_S / 10)
                continue
            torn_seq, timeout_known, real_time = None, timeout, board_now != board_now
            if state != RUNNING:
                return state
            if not real_time:  # the board runs on simulated time
                now = board_now
            if orphaned or (timeout > 0 and now - last > timeout):
                return _expire(m)
            time.sleep(POLL_S)
        return RUNNING
    finally:
        m.close()


def _expire(m: mmap.mmap) -> int:
    """Set the record's ``expired`` flag (the amplifier at 0 V from now on)."""
    _FLAG.pack_into(m, _WRITER.size, 1)
    m.flush()
    return EXPIRED


def start_watchdog_process(path: str | Path) -> subprocess.Popen[bytes]:
    """Start :func:`watch` on ``path`` in its own process and session (a Ctrl-C or a kill of
    the controlling process does not reach it).

    This file is run as a script in isolated mode (``python -I -S .../sim_board.py FILE``): it
    needs only the standard library, so the watchdog is up in tens of milliseconds instead of
    the seconds that importing ``plant`` (CasADi) takes.
    """
    return subprocess.Popen(
        [sys.executable, "-I", "-S", str(Path(__file__).resolve()), str(path), str(os.getpid())],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


if __name__ == "__main__":  # pragma: no cover - run by start_watchdog_process
    sys.exit(0 if watch(sys.argv[1], owner=int(sys.argv[2])) in (STOPPED, EXPIRED) else 1)
