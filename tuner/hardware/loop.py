"""The paced loop: one iteration per tick t_k = k / rate on the rig's clock, safely stopped.

After opening the rig, the loop arms its watchdog (:meth:`plant.rig.Rig.start_sampling`
with :attr:`tuner.hardware.experiment.RunSpec.watchdog_timeout`): if this process stops
writing - killed, hung, out of memory - the board itself puts 0 V on the motor.

Per iteration:

1. wait for the tick (a hardware-timed board: its next sample), read the rig (theta from
   the encoder, alpha from the gauge);
2. stop if |alpha| or |theta| is beyond its limit (before anything is written);
3. velocities from the derivative filters, and for a ``step`` V_cmd = K . e with
   e = [alpha, theta - theta_d, alpha_dot, theta_dot] (the gains file's law), for a ``pulse``
   the open-loop doublet voltage; then the clamp: all by the one sampled law,
   :class:`tuner.control.sampled_law.SampledController`;
4. write V = clip(V_cmd, +-voltage_limit_V), log the sample with the voltage the rig says
   it applied;
5. count a missed deadline when the iteration ends after the next tick (the loop then skips
   the ticks that have passed, keeping the time grid; a hardware-timed board reports the
   samples it skipped as overruns); stop when more than ``max_deadline_misses`` were missed.

Ctrl-C (SIGINT), SIGTERM, SIGHUP, SIGQUIT and SIGUSR1 never raise inside the loop:
:func:`stop_signals` records them and the loop ends at the next tick as ``interrupted``.
The handlers are installed for the
whole run, even where the shell made the process ignore SIGINT (``cltune rig ... &`` from a
script), and stay until the record is on disk, so no burst of signals can skip the stop or
the log. Whatever ends the loop - the end of the record, a limit, the missed-deadline
budget, a rig fault or any other exception (``SystemExit`` and ``GeneratorExit`` from the
rig included), a signal - 0 V is written (retrying once), that write is logged as the last
row (phase ``stop``) and the rig is closed. :func:`run_paced` returns how it ended
(:class:`LoopEnd`).
"""

from __future__ import annotations

import contextlib
import math
import signal
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from plant.rig import Rig
from tuner.control.sampled_law import SampledController
from tuner.hardware.experiment import RunSpec
from tuner.hardware.log import LogBuffer, LogStream, describe_rig, format_row
from tuner.hardware.signals import STOP_SIGNALS, handling_signals

__all__ = [
    "RIG_STOP_SIGNALS",
    "LoopEnd",
    "Progress",
    "handling_signals",
    "run_paced",
    "stop_signals",
]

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
    rig : dict or None
        The rig's :meth:`~plant.rig.Rig.describe` once sampling started (its clock and
        watchdog), or None when it did not start.
    """

    status: str
    message: str
    misses: int
    stop_written: bool
    rig: dict[str, Any] | None = None


class _Interrupted(Exception):
    """A recorded SIGINT or SIGTERM, raised by the loop itself at a tick."""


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


RIG_STOP_SIGNALS = STOP_SIGNALS + tuple(
    getattr(signal, name) for name in ("SIGUSR1",) if hasattr(signal, name)
)
"""The signals that stop a rig run at the next tick (0 V, the stop row, the log whole):
Ctrl-C, ``kill``, a closed terminal (SIGHUP), Ctrl-\\ (SIGQUIT) and SIGUSR1, whose default
would kill the process with the amplifier held (until the board's watchdog fires) and the
log without its footer."""


@contextlib.contextmanager
def stop_signals(received: list[str]) -> Iterator[None]:
    """The :data:`RIG_STOP_SIGNALS` are recorded in ``received`` (their names), never
    raised, until the block ends (main thread only; elsewhere Python cannot take signals
    anyway).

    A SIGINT that the process was started ignoring (a background job of a script) is
    handled too: a rig run must stop on ``kill -INT``.
    """

    def handler(signum: int, frame: Any) -> None:
        if len(received) < 100:  # a burst of signals is one request to stop
            received.append(signal.Signals(signum).name)

    with handling_signals(RIG_STOP_SIGNALS, handler):
        yield


@dataclass
class _Sinks:
    """Where the rows go: kept in memory (for the report) and streamed to disk."""

    memory: LogBuffer
    stream: LogStream | None

    def add(self, row: tuple[float, ...], phase: str) -> None:
        self.memory.add(row, phase)
        if self.stream is not None:
            self.stream.put(format_row(row, phase))


def run_paced(
    rig: Rig,
    ctrl: SampledController,
    spec: RunSpec,
    log: LogBuffer,
    *,
    progress: Progress,
    stream: LogStream | None = None,
    received: list[str] | None = None,
) -> LoopEnd:
    """Run ``spec`` on the opened ``rig`` with the law ``ctrl``, logging into ``log`` (and
    ``stream``), then stop and close it.

    Parameters
    ----------
    rig : Rig
        Opened; it is always closed on return.
    ctrl : SampledController
        The law (velocities, command, clamp) at the rate of ``spec``.
    spec : RunSpec
        Experiment and limits.
    log : LogBuffer
        Receives one row per sample and the final ``stop`` row.
    progress : callable
        Called with a line of text about once per second of experiment time.
    stream : LogStream, optional
        Also receives every row, for ``log.csv`` on disk while the run goes.
    received : list of str, optional
        The signals recorded by :func:`stop_signals` (the caller installs them around the
        whole run); the loop stops at the tick after one arrives.
    """
    received = [] if received is None else received
    sinks = _Sinks(log, stream)
    state = _Progress()
    status, message = "completed", f"completed {spec.duration:g} s"
    described = None
    try:
        rig.start_sampling(spec.period, spec.watchdog_timeout)
        described = describe_rig(rig)
        _run_ticks(rig, ctrl, spec, sinks, progress, state, received)
    except _LimitTrip as exc:
        status, message = "limit", str(exc)
    except _DeadlineBudget as exc:
        status, message = "deadline", str(exc)
    except _Interrupted as exc:
        status, message = "interrupted", f"interrupted ({exc}) at t = {state.t_last:.3f} s"
    except KeyboardInterrupt:  # raised by a rig or a callback, not by our handlers
        status, message = "interrupted", f"interrupted (Ctrl-C) at t = {state.t_last:.3f} s"
    except BaseException as exc:  # SystemExit / GeneratorExit from a rig too: keep the log
        status = "fault"
        message = f"fault at t = {state.t_last:.3f} s: {_one_line(exc)}"
    finally:
        stop_written, notes = _stop(rig, sinks, state)
    if received and status == "completed":
        status, message = "interrupted", f"interrupted ({_signal_names(received)}) while stopping"
    for note in notes:
        message += f"; {note}"
        if status == "completed":
            status = "fault"
    return LoopEnd(
        status=status,
        message=message,
        misses=state.misses,
        stop_written=stop_written,
        rig=described,
    )


def _signal_names(received: list[str]) -> str:
    """'SIGINT' or 'SIGINT x400' for what :func:`stop_signals` recorded."""
    first = received[0]
    return first if len(received) == 1 else f"{first} x{len(received)}"


def _run_ticks(
    rig: Rig,
    ctrl: SampledController,
    spec: RunSpec,
    sinks: _Sinks,
    progress: Progress,
    state: _Progress,
    received: list[str],
) -> None:
    """The iterations k = 0 .. n_samples - 1, then the last voltage held for its period."""
    period = spec.period
    hardware_timed = bool(getattr(rig, "hardware_timed", False))
    state.t_start = 0.0 if hardware_timed else rig.now()
    k = 0
    missed = 0
    next_report = 1.0
    while k <= spec.n_samples - 1:
        rig.wait_until(state.t_start + k * period)
        if received:
            raise _Interrupted(_signal_names(received))
        t, loop_time, overruns = _iteration(rig, ctrl, spec, sinks, state, missed)
        if t >= next_report:
            progress(f"rig: t = {t:.1f} / {spec.duration:g} s")
            next_report += 1.0
        if hardware_timed:  # the board skipped `overruns` samples before this one
            if overruns:
                state.misses += 1
                _check_budget(spec, state, loop_time)
            k, missed = k + 1 + overruns, 0
        else:
            k_next = _next_tick(rig, spec, state, k + 1, loop_time)
            k, missed = k_next, k_next - (k + 1)
    # Normal end: hold the last voltage for its full period, then stop.
    rig.wait_until(state.t_start + k * period)


def _iteration(
    rig: Rig,
    ctrl: SampledController,
    spec: RunSpec,
    sinks: _Sinks,
    state: _Progress,
    missed: int,
) -> tuple[float, float, int]:
    """Read, check the limits, compute and write the voltage, log the sample (with the
    ticks ``missed`` before it); (t, loop time [s] read to write on the wall clock, samples
    the board skipped before this one)."""
    w0 = time.perf_counter()
    m = rig.read()
    overruns = int(getattr(m, "overruns", 0) or 0)
    missed += overruns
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
    applied = rig.write(v_app)
    loop_time = time.perf_counter() - w0
    if applied is not None:  # what the board says it put out (its own clamp included)
        v_app = float(applied)
    row = (t, theta, alpha, v_cmd, v_app, loop_time, theta_dot, alpha_dot)
    sinks.add((*row, m.encoder_counts, m.gauge_volts, missed), phase)
    return t, loop_time, overruns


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
    _check_budget(spec, state, loop_time)
    # Keep the time grid: skip the ticks that have already passed.
    return math.floor((now - state.t_start) / period) + 1


def _check_budget(spec: RunSpec, state: _Progress, loop_time: float) -> None:
    if state.misses > spec.max_deadline_misses:
        raise _DeadlineBudget(
            f"missed {state.misses} deadlines (budget {spec.max_deadline_misses}) "
            f"at {spec.rate_hz:g} Hz; last iteration took "
            f"{loop_time * 1e3:.3f} ms against a {spec.period * 1e3:.3f} ms period"
        )


def _stop(rig: Rig, sinks: _Sinks, state: _Progress) -> tuple[bool, list[str]]:
    """Write 0 V, log it as the ``stop`` row and close the rig; (0 V written, notes of what
    failed)."""
    stop_written, stop_note = _safe_stop(rig)
    try:
        t_stop = rig.now() - state.t_start
    except BaseException:
        t_stop = state.t_last
    t_stop = max(t_stop, state.t_last) if math.isfinite(t_stop) else state.t_last
    sinks.memory.add_stop(t_stop, state.last_theta, state.last_alpha, stop_written)
    if sinks.stream is not None:
        sinks.stream.put(sinks.memory.row_text(sinks.memory.n - 1))
    close_note = _safe_close(rig)
    return stop_written, [n for n in (stop_note, close_note) if n]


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
