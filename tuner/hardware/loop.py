"""The paced loop: one iteration per tick t_k = k / rate on the rig's clock, safely stopped.

Per iteration:

1. wait for the tick, read the rig (theta from the encoder, alpha from the gauge);
2. stop if |alpha| or |theta| is beyond its limit (before anything is written);
3. velocities from the derivative filters, and for a ``step`` V_cmd = K . e with
   e = [alpha, theta - theta_d, alpha_dot, theta_dot] (the gains file's law), for a ``pulse``
   the open-loop doublet voltage; then the clamp: all by the one sampled law,
   :class:`tuner.control.sampled_law.SampledController`;
4. write V_applied = clip(V_cmd, +-voltage_limit_V) and log the sample;
5. count a missed deadline when the iteration ends after the next tick (the loop then skips
   the ticks that have passed, keeping the time grid); stop when more than
   ``max_deadline_misses`` were missed.

Whatever ends the loop - the end of the record, a limit, the missed-deadline budget, a rig
fault or any other exception, Ctrl-C or SIGTERM - 0 V is written (retrying once), that write
is logged as the last row (phase ``stop``) and the rig is closed, with Ctrl-C and SIGTERM
deferred meanwhile. :func:`run_paced` returns how it ended (:class:`LoopEnd`).
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from plant.rig import Rig
from tuner.control.sampled_law import SampledController
from tuner.hardware.experiment import RunSpec
from tuner.hardware.log import LogBuffer

__all__ = ["LoopEnd", "Progress", "run_paced", "signals_deferred"]

Progress = Callable[[str], None]
"""Called with a line of text about once per second of experiment time."""


@dataclass(frozen=True)
class LoopEnd:
    """How the paced loop ended.

    Attributes
    ----------
    status : str
        ``completed`` (the record ran to its end), ``limit``, ``deadline``, ``fault`` or
        ``interrupted``.
    message : str
        One line saying why (with the notes of a failed 0 V write or close).
    misses : int
        Missed deadlines.
    stop_written : bool
        True when the final 0 V write succeeded.
    """

    status: str
    message: str
    misses: int
    stop_written: bool


class _Terminated(BaseException):
    """Raised in the loop by the SIGTERM handler (a BaseException, like KeyboardInterrupt)."""


class _LimitTrip(Exception):
    pass


class _DeadlineBudget(Exception):
    pass


@dataclass
class _Progress:
    """What the loop knows so far (for the stop row and the messages)."""

    t_start: float = 0.0
    t_last: float = 0.0
    last_theta: float = math.nan
    last_alpha: float = math.nan
    misses: int = 0


@contextlib.contextmanager
def _terminate_as_exception() -> Iterator[None]:
    """SIGTERM raises :class:`_Terminated` inside the loop (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise _Terminated(f"signal {signal.Signals(signum).name}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def signals_deferred(received: list[str]) -> Iterator[None]:
    """While the rig is being stopped (or the log written), Ctrl-C and SIGTERM are recorded
    in ``received``, not raised (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        received.append(signal.Signals(signum).name)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run_paced(
    rig: Rig,
    ctrl: SampledController,
    spec: RunSpec,
    log: LogBuffer,
    *,
    progress: Progress,
    on_open_failure: Callable[[], None],
) -> LoopEnd:
    """Open ``rig``, run ``spec`` on it with the law ``ctrl`` logging into ``log``, stop it.

    Parameters
    ----------
    rig : Rig
        Not yet opened; it is always closed on return.
    ctrl : SampledController
        The law (velocities, command, clamp) at the rate of ``spec``.
    spec : RunSpec
        Experiment and limits.
    log : LogBuffer
        Receives one row per sample and the final ``stop`` row.
    progress : callable
        Called with a line of text about once per second of experiment time.
    on_open_failure : callable
        Called when the rig cannot be opened, before the error propagates.

    Raises
    ------
    RigError
        The rig could not be opened (nothing has run).
    KeyboardInterrupt
        SIGTERM or Ctrl-C while opening the rig.
    """
    with _terminate_as_exception():
        _open(rig, on_open_failure)
        state = _Progress()
        status, message = "completed", f"completed {spec.duration:g} s"
        try:
            _run_ticks(rig, ctrl, spec, log, progress, state)
        except _LimitTrip as exc:
            status, message = "limit", str(exc)
        except _DeadlineBudget as exc:
            status, message = "deadline", str(exc)
        except KeyboardInterrupt:
            status, message = "interrupted", f"interrupted (Ctrl-C) at t = {state.t_last:.3f} s"
        except _Terminated as exc:
            status, message = "interrupted", f"interrupted ({exc}) at t = {state.t_last:.3f} s"
        except Exception as exc:
            status = "fault"
            message = f"fault at t = {state.t_last:.3f} s: {_one_line(exc)}"
        finally:
            stop_written, notes, received = _stop(rig, log, state)
        if received and status == "completed":
            status, message = "interrupted", f"interrupted ({received[0]}) while stopping"
        for note in notes:
            message += f"; {note}"
            if status == "completed":
                status = "fault"
    return LoopEnd(status=status, message=message, misses=state.misses, stop_written=stop_written)


def _open(rig: Rig, on_failure: Callable[[], None]) -> None:
    """Open ``rig``; a failure propagates (nothing has been written to the motor yet)."""
    try:
        rig.open()
    except BaseException as exc:
        on_failure()
        if isinstance(exc, _Terminated):
            _safe_close(rig)
            raise KeyboardInterrupt(f"{exc} while opening the rig") from None
        raise


def _run_ticks(
    rig: Rig,
    ctrl: SampledController,
    spec: RunSpec,
    log: LogBuffer,
    progress: Progress,
    state: _Progress,
) -> None:
    """The iterations k = 0 .. n_samples - 1, then the last voltage held for its period."""
    period = spec.period
    state.t_start = rig.now()
    k = 0
    next_report = 1.0
    while k <= spec.n_samples - 1:
        rig.wait_until(state.t_start + k * period)
        t, loop_time = _iteration(rig, ctrl, spec, log, state)
        if t >= next_report:
            progress(f"rig: t = {t:.1f} / {spec.duration:g} s")
            next_report += 1.0
        k = _next_tick(rig, spec, state, k + 1, loop_time)
    # Normal end: hold the last voltage for its full period, then stop.
    rig.wait_until(state.t_start + k * period)


def _iteration(
    rig: Rig, ctrl: SampledController, spec: RunSpec, log: LogBuffer, state: _Progress
) -> tuple[float, float]:
    """Read, check the limits, compute and write the voltage, log the sample; (t, loop
    time [s], read to write on the wall clock)."""
    w0 = time.perf_counter()
    m = rig.read()
    t = m.t - state.t_start
    theta, alpha = float(m.theta), float(m.alpha)
    state.t_last, state.last_theta, state.last_alpha = t, theta, alpha
    if not (math.isfinite(theta) and math.isfinite(alpha)):
        raise ValueError(f"non-finite measurement theta={theta!r}, alpha={alpha!r}")
    _check_limits(spec, theta, alpha, t)
    theta_dot, alpha_dot = ctrl.velocities(theta, alpha)  # k = 0: at rest
    if spec.experiment == "step":
        v_cmd, v_app = ctrl.command(theta, alpha, theta_dot, alpha_dot)
        phase = "control"
    else:
        v_cmd, phase = spec.pulse_voltage(t)
        v_app = ctrl.clamp(v_cmd)
    if not math.isfinite(v_cmd):
        raise ValueError(f"non-finite commanded voltage {v_cmd!r}")
    rig.write(v_app)
    loop_time = time.perf_counter() - w0
    row = (t, theta, alpha, v_cmd, v_app, loop_time, theta_dot, alpha_dot)
    log.add((*row, m.encoder_counts, m.gauge_volts), phase)
    return t, loop_time


def _check_limits(spec: RunSpec, theta: float, alpha: float, t: float) -> None:
    """Raise :class:`_LimitTrip` when |alpha| or |theta| [rad] is beyond its limit."""
    if abs(alpha) > spec.alpha_limit:
        raise _LimitTrip(
            f"tip deflection |alpha| = {math.degrees(abs(alpha)):.2f} deg exceeded "
            f"the limit {math.degrees(spec.alpha_limit):g} deg at t = {t:.3f} s"
        )
    if abs(theta) > spec.theta_limit:
        raise _LimitTrip(
            f"hub angle |theta| = {math.degrees(abs(theta)):.2f} deg exceeded "
            f"the limit {math.degrees(spec.theta_limit):g} deg at t = {t:.3f} s"
        )


def _next_tick(rig: Rig, spec: RunSpec, state: _Progress, k: int, loop_time: float) -> int:
    """The next tick to wait for: ``k``, or after a missed deadline the first one still
    ahead; raise :class:`_DeadlineBudget` when the budget of misses is spent."""
    period = spec.period
    now = rig.now()
    if now <= state.t_start + k * period:
        return k
    state.misses += 1
    if state.misses > spec.max_deadline_misses:
        raise _DeadlineBudget(
            f"missed {state.misses} deadlines (budget {spec.max_deadline_misses}) "
            f"at {spec.rate_hz:g} Hz; last iteration took "
            f"{loop_time * 1e3:.3f} ms against a {period * 1e3:.3f} ms period"
        )
    # Keep the time grid: skip the ticks that have already passed.
    return math.floor((now - state.t_start) / period) + 1


def _stop(rig: Rig, log: LogBuffer, state: _Progress) -> tuple[bool, list[str], list[str]]:
    """Write 0 V, log it as the ``stop`` row and close the rig, signals deferred;
    (0 V written, notes of what failed, signals received meanwhile)."""
    received: list[str] = []
    with signals_deferred(received):
        stop_written, stop_note = _safe_stop(rig)
        try:
            t_stop = rig.now() - state.t_start
        except Exception:
            t_stop = state.t_last
        log.add_stop(max(t_stop, state.t_last), state.last_theta, state.last_alpha, stop_written)
        close_note = _safe_close(rig)
    return stop_written, [n for n in (stop_note, close_note) if n], received


def _one_line(exc: BaseException | None) -> str:
    """``exc`` as one line: its type and its message with the white space folded."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _safe_stop(rig: Rig) -> tuple[bool, str]:
    """Write 0 V, retrying once; (success, note for the message)."""
    error: BaseException | None = None
    for _ in range(2):
        try:
            rig.write(0.0)
            return True, ""
        except BaseException as exc:  # even a KeyboardInterrupt must not skip the retry
            error = exc
    return False, f"the final 0 V write FAILED ({_one_line(error)}); check the amplifier"


def _safe_close(rig: Rig) -> str:
    """Close ``rig``; a note for the message when that fails, else ''."""
    try:
        rig.close()
        return ""
    except BaseException as exc:
        return f"closing the rig failed ({_one_line(exc)})"
