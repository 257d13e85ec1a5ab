"""What every rig shares: the :class:`Rig` protocol, a :class:`Measurement`, the wall clock
and the context-manager plumbing of the backends (:mod:`plant.rig`, docs/hardware.md).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Protocol, runtime_checkable

from plant.errors import RigError
from plant.validation import is_real


@dataclass(frozen=True)
class Measurement:
    """One reading of the rig.

    Attributes
    ----------
    t : float
        Time stamp [s] on the rig's clock (seconds since :meth:`Rig.open`).
    encoder_counts : int
        Raw hub encoder count (zeroed at open).
    gauge_volts : float
        Raw strain-gauge voltage [V].
    theta : float
        Hub angle counts * 2 pi / counts_per_rev [rad].
    alpha : float
        Tip deflection angle 0.0254 * V / L (Appendix A) [rad].
    overruns : int
        Samples of a hardware-timed rig that were skipped before this one because the
        program was late (0 for a rig paced in software; the runner counts those itself).
    """

    t: float
    encoder_counts: int
    gauge_volts: float
    theta: float
    alpha: float
    overruns: int = 0


@runtime_checkable
class Rig(Protocol):
    """What the runner needs from a flexible-link rig.

    ``open`` zeroes the encoder and starts the clock; ``start_sampling(period_s,
    watchdog_timeout_s)`` arms the watchdog (and on a board that can, starts hardware-timed
    sampling: then ``hardware_timed`` is True, ``read`` blocks until the next sample of the
    board's clock and ``wait_until`` does nothing); ``read`` returns a :class:`Measurement`;
    ``write`` sets the motor voltage [V] (held until the next write, reloading the watchdog)
    and returns the voltage applied after the rig's clamp to +-``amplifier_limit_V``;
    ``close`` writes 0 V, stops the watchdog and releases the hardware (idempotent). ``now``
    is the rig's clock [s since open] and ``wait_until(t)`` returns once ``now() >= t``.
    ``describe`` gives the configuration for log headers.
    """

    hardware_timed: bool
    amplifier_limit_V: float

    def open(self) -> None: ...

    def start_sampling(self, period_s: float, watchdog_timeout_s: float) -> None: ...

    def read(self) -> Measurement: ...

    def write(self, volts: float) -> float: ...

    def close(self) -> None: ...

    def now(self) -> float: ...

    def wait_until(self, t: float) -> None: ...

    def describe(self) -> dict[str, Any]: ...

    def __enter__(self) -> Rig: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


class WallClock:
    """Seconds since :meth:`start` on ``time.perf_counter``, with a precise wait.

    ``wait_until`` sleeps until :attr:`SPIN_S` before the target (``time.sleep`` overshoots
    by ~0.05-0.1 ms on Linux) and spins for the rest, so ticks land within microseconds while
    the process sleeps most of each period (a loop that spins all the time is the first one
    the scheduler preempts on a busy machine).
    """

    SPIN_S = 0.3e-3

    def __init__(self) -> None:
        self._t0 = time.perf_counter()

    def start(self) -> None:
        """Restart the clock at 0."""
        self._t0 = time.perf_counter()

    def now(self) -> float:
        """Seconds since :meth:`start`."""
        return time.perf_counter() - self._t0

    def wait_until(self, t: float) -> None:
        """Return once :meth:`now` >= ``t``."""
        remaining = t - self.now()
        if remaining > self.SPIN_S:
            time.sleep(remaining - self.SPIN_S)
        while self.now() < t:
            pass


def _check_volts(volts: Any) -> float:
    if not is_real(volts):
        raise RigError(f"write: expected a voltage in volts, got {volts!r}")
    v = float(volts)
    if not math.isfinite(v):
        raise RigError(f"write: refusing a non-finite voltage {v!r}; nothing was written")
    return v


class _RigBase:
    """Context-manager plumbing shared by the backends."""

    def __enter__(self) -> _RigBase:
        self.open()  # type: ignore[attr-defined]
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()  # type: ignore[attr-defined]
