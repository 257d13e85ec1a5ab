"""The Quanser backend: a HIL board (Q2-USB by default) over ``quanser.hardware.HIL``.

Quanser's QUARC / Quanser SDK Python packages are not on PyPI, so the import is lazy;
without them, opening the rig raises a :class:`~plant.errors.RigUnavailableError` saying how
to install them. A ``hil_factory`` argument replaces the real HIL (tests use a fake).

The HIL Python API as Quanser documents it (QUARC / Quanser SDK Python reference,
``quanser.hardware.HIL``, pages "Watchdog" and "Task IO"; the same text is in the
package source ``quanser/hardware/hil.py``; examples in Quanser's
``quanser_sdk_examples``, ``python/hardware/position_control_example.py`` and
``hil_task_read_example.py``):

- ``watchdog_set_analog_expiration_state(channels, num_channels, voltages)``: the
  output voltages on expiry; "must be set prior to starting the watchdog timer";
  "most cards do not allow this state to be configured" (then it raises, error
  ``HIL_WATCHDOG_SET_ANALOG_EXPIRATION_STATE_NOT_SUPPORTED``, 591). The Q8 series
  also need the digital outputs set to go tristate
  (``watchdog_set_digital_expiration_state``); this rig drives no digital output
  and does not set them.
- ``watchdog_start(timeout)`` [s]; ``watchdog_reload()`` returns True when reloaded
  before expiry, False when it had expired; ``watchdog_stop()`` does not clear an
  expired state, ``watchdog_clear()`` does (after an expiry the board refuses access
  until then).
- ``task_create_reader(samples_in_buffer, analog_channels, num_analog_channels,
  encoder_channels, num_encoder_channels, digital_channels, num_digital_channels,
  other_channels, num_other_channels)`` returns the task handle;
  ``task_start(task, clock, frequency, num_samples)``; ``task_stop(task)``;
  ``task_delete(task)``. ``Clock.HARDWARE_CLOCK_0 = 0``, ``HIL.INFINITE =
  0x7fffffff``.
- ``task_read(task, num_samples, analog_buffer, encoder_buffer, digital_buffer,
  other_buffer)`` blocks until ``num_samples`` are in the task buffer and returns how
  many it read (fewer if the task stopped); buffers hold the samples one after the
  other. In the default buffer mode (``BufferOverflowMode.ERROR_ON_OVERFLOW``) a task
  buffer that overflowed makes the next read raise ``QERR_BUFFER_OVERFLOW`` (111);
  ``task_get_buffer_overflows`` counts overflows only in the other modes.

Not stated there, hence estimated or assumed here: how many samples are waiting in
a task buffer (no call returns it; :meth:`QuanserRig.read` estimates it from the host
clock); whether the first sample is taken at ``task_start`` or a period later (the estimate
assumes the later); whether a Q2-USB supports the analog expiration state (if it does not,
:meth:`QuanserRig.start_sampling` raises).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.errors import ConfigError, RigError, RigUnavailableError
from plant.parameters import FlexibleLinkParams
from plant.rig.base import Measurement, WallClock, _check_volts, _RigBase
from plant.sensors import (
    ENCODER_COUNTS_PER_REV,
    GAUGE_V_PER_INCH,
    encoder_resolution,
    gauge_volts_to_alpha,
)
from plant.validation import is_whole, positive, real, whole

QUANSER_INSTALL_HINT = (
    "the Python package quanser.hardware is not importable; it is not on PyPI: install "
    "Quanser's QUARC or the Quanser SDK, then the Python packages it ships (the 'quanser' "
    "wheels, installed with pip from the SDK's python folder, see docs/hardware.md), "
    "or use --backend sim"
)


def _hil_message(exc: BaseException) -> str:
    """The text of a HIL error (HILError.get_error_message when present)."""
    getter = getattr(exc, "get_error_message", None)
    if callable(getter):
        try:
            return str(getter())
        except Exception:  # pragma: no cover - a broken driver message is still an error
            pass
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def _import_hil() -> Callable[[str, str], Any]:
    try:
        from quanser.hardware import HIL  # type: ignore[import-not-found]
    except ImportError:
        raise RigUnavailableError(f"backend quanser: {QUANSER_INSTALL_HINT}") from None
    return HIL


class QuanserRig(_RigBase):
    """A Quanser SRV02 + flexible link on a HIL board (``quanser.hardware.HIL``).

    Default wiring (Q2-USB; check yours): encoder channel 0 = SRV02 load-shaft encoder,
    analog input 0 = FLEXGAGE strain-gauge output, analog output 0 = amplifier command.

    Two ways to pace the loop. Software paced (after :meth:`open` alone): :meth:`read` reads
    the inputs at once and :meth:`wait_until` waits on the host clock. Hardware timed (after
    :meth:`start_sampling`): the board's watchdog guards the motor output and a HIL task
    samples the inputs on the board's clock; :meth:`read` blocks until the next sample,
    :meth:`wait_until` returns at once and every :meth:`write` reloads the watchdog.

    Parameters
    ----------
    board_type, board_id : str
        HIL board type and identifier (default ``"q2_usb"``, ``"0"``).
    encoder_channel, gauge_channel, motor_channel : int
        Encoder input, analog input and analog output channel numbers (default 0, 0, 0).
    L_link : float
        Link length for alpha = 0.0254 V / L [m] (default Table 1, 16.5 in).
    counts_per_rev : int
        Encoder counts per revolution in quadrature (default 4096).
    gauge_v_per_inch : float
        Gauge calibration [V per inch of tip deflection] (Appendix A: 1).
    encoder_sign, gauge_sign : int
        +1 or -1 to make theta and alpha positive in the model's direction.
    amplifier_gain : float
        Amplifier gain [V at the motor per V at the board] (VoltPAQ-X1 / UPM: 1); the board
        writes volts / amplifier_gain.
    max_output_V : float
        The board output is clamped to +-max_output_V [V] (default 10, the Q2-USB range).
    hil_factory : callable, optional
        ``hil_factory(board_type, board_id)`` returning an opened HIL-like object (default:
        ``quanser.hardware.HIL``, imported when the rig opens).
    host_clock : callable, optional
        Monotonic host time [s] (default ``time.perf_counter``); with hardware timing it only
        tells whether samples are already waiting at a read (:meth:`read`). Tests pass the
        clock of a fake board.
    """

    def __init__(
        self,
        *,
        board_type: str = "q2_usb",
        board_id: str = "0",
        encoder_channel: int = 0,
        gauge_channel: int = 0,
        motor_channel: int = 0,
        L_link: float = FlexibleLinkParams().L_link,
        counts_per_rev: int = ENCODER_COUNTS_PER_REV,
        gauge_v_per_inch: float = GAUGE_V_PER_INCH,
        encoder_sign: int = 1,
        gauge_sign: int = 1,
        amplifier_gain: float = 1.0,
        max_output_V: float = 10.0,
        hil_factory: Callable[[str, str], Any] | None = None,
        host_clock: Callable[[], float] | None = None,
    ) -> None:
        for name, value in (("board_type", board_type), ("board_id", board_id)):
            if not isinstance(value, str) or not value:
                raise ConfigError(f"{name}: expected a non-empty string, got {value!r}")
        for name, ch in (
            ("encoder_channel", encoder_channel),
            ("gauge_channel", gauge_channel),
            ("motor_channel", motor_channel),
        ):
            whole(name, ch, lo=0)
        for name, sign in (("encoder_sign", encoder_sign), ("gauge_sign", gauge_sign)):
            if not is_whole(sign) or sign not in (1, -1):
                raise ConfigError(f"{name}: expected +1 or -1, got {sign!r}")
        for name, value in (
            ("L_link", L_link),
            ("gauge_v_per_inch", gauge_v_per_inch),
            ("amplifier_gain", amplifier_gain),
            ("max_output_V", max_output_V),
        ):
            positive(name, value)
        whole("counts_per_rev", counts_per_rev, lo=1)
        self.board_type, self.board_id = board_type, board_id
        self.L_link = float(L_link)
        self.counts_per_rev = counts_per_rev
        self._q = encoder_resolution(counts_per_rev)  # one count [rad], once, not per read
        self.gauge_v_per_inch = float(gauge_v_per_inch)
        self.encoder_sign, self.gauge_sign = encoder_sign, gauge_sign
        self.amplifier_gain = float(amplifier_gain)
        self.max_output_V = float(max_output_V)
        self._factory = hil_factory
        self._host_time = time.perf_counter if host_clock is None else host_clock
        self._enc_ch = np.array([encoder_channel], dtype=np.uint32)
        self._ai_ch = np.array([gauge_channel], dtype=np.uint32)
        self._ao_ch = np.array([motor_channel], dtype=np.uint32)
        self._enc_buf = np.zeros(1, dtype=np.int32)
        self._ai_buf = np.zeros(1, dtype=np.float64)
        self._ao_buf = np.zeros(1, dtype=np.float64)
        self._card: Any = None
        self._timing: _HardwareTiming | None = None
        self._clock = WallClock()

    def open(self) -> None:
        """Open the board, write 0 V and zero the encoder; on failure nothing stays open."""
        if self._card is not None:
            return
        factory = self._factory or _import_hil()
        try:
            card = factory(self.board_type, self.board_id)
        except Exception as exc:
            raise RigError(
                f"quanser: cannot open board {self.board_type!r} id {self.board_id!r} "
                f"({_hil_message(exc)}); check that it is connected and not used by another "
                "program"
            ) from None
        self._card = card
        self._timing = None
        try:
            self._write_zero(card)
            self._enc_buf[0] = 0
            card.set_encoder_counts(self._enc_ch, 1, self._enc_buf)
        except Exception as exc:
            self._card = None
            try:
                card.close()
            except Exception:
                pass
            raise RigError(
                f"quanser: board opened but setup failed ({_hil_message(exc)})"
            ) from None
        self._clock.start()

    @property
    def hardware_timed(self) -> bool:
        """True from a successful :meth:`start_sampling` until :meth:`close`."""
        return self._timing is not None and self._timing.running

    def start_sampling(self, period_s: float, watchdog_timeout_s: float) -> None:
        """Arm the board's watchdog and sample the inputs on the board's clock.

        Called once, after :meth:`open` and before the first read or write. In the order of
        the HIL reference's watchdog example: the motor channel's watchdog expiration state is
        set to 0 V, a reader task on the gauge and encoder channels is created with a buffer of
        ceil(watchdog_timeout_s / period_s) + 2 samples, the watchdog is started with
        ``watchdog_timeout_s`` and the task started at 1 / period_s on the board's clock
        ``Clock.HARDWARE_CLOCK_0`` for ``HIL.INFINITE`` samples. From then on every
        :meth:`write` reloads the watchdog; when no write comes within ``watchdog_timeout_s``
        (the process killed or hung) the board itself sets the motor output to 0 V; the
        first write must come within that time of this call, too. A loop that falls behind
        by more than the buffer has let the watchdog expire as well.

        Parameters
        ----------
        period_s : float
            Sample period [s], in [1e-5, 1].
        watchdog_timeout_s : float
            Watchdog timeout [s], from 2 sample periods to 1 s.

        Raises
        ------
        ConfigError
            A period or timeout out of range (nothing is changed).
        RigError
            The board is not open, sampling already started, or a HIL call failed (a board
            whose watchdog cannot set its analog outputs, a task the board cannot run): the
            message names the step and carries the HIL's. Whatever was set up is undone and
            0 V written; the board stays open for :meth:`close`. The rig never runs a real
            board without its watchdog: there is no fallback to software pacing.
        See the module docstring for the HIL calls as Quanser documents them.
        """
        card = self._require_open("start_sampling")
        if self._timing is not None:
            raise RigError("quanser: start_sampling was already called on this board")
        period = real("period_s", period_s, lo=_MIN_PERIOD_S, hi=_MAX_WATCHDOG_S)
        timeout = real("watchdog_timeout_s", watchdog_timeout_s, lo=2 * period, hi=_MAX_WATCHDOG_S)
        timing = _HardwareTiming(period, timeout, math.ceil(timeout / period - 1e-9) + 2)
        self._timing = timing
        self._arm_board(card, timing)
        timing.running = True
        timing.anchor = self._host_time() + period  # sample 0 at the latest a period on

    def _arm_board(self, card: Any, timing: _HardwareTiming) -> None:
        """The HIL calls of :meth:`start_sampling`, in the order of the HIL reference's
        watchdog example; when one fails, whatever was set up is undone, 0 V written and a
        RigError raised that names the step."""
        step = "setting the watchdog's 0 V expiration state on the motor channel"
        try:
            card.watchdog_set_analog_expiration_state(self._ao_ch, 1, np.zeros(1))
            step = "creating the hardware-timed reader task"
            timing.task = card.task_create_reader(
                timing.buffer_samples, self._ai_ch, 1, self._enc_ch, 1, None, 0, None, 0
            )
            step = "starting the watchdog"
            card.watchdog_start(timing.watchdog_timeout_s)
            timing.watchdog_armed = True
            step = "starting the reader task on HARDWARE_CLOCK_0"
            card.task_start(timing.task, _HARDWARE_CLOCK_0, 1.0 / timing.period_s, _HIL_INFINITE)
        except Exception as exc:
            self._timing = None
            undo: list[str] = []
            _attempt(undo, "writing 0 V", lambda: self._write_zero(card))
            _end_timing(card, timing, undo)
            undone = f"; undoing it also failed: {'; '.join(undo)}" if undo else ""
            raise RigError(
                f"quanser: cannot sample on the board's clock: {step} failed "
                f"({_hil_message(exc)}){undone}; the rig does not run without the board's "
                "watchdog"
            ) from None

    def now(self) -> float:
        """Wall-clock seconds since open."""
        return self._clock.now()

    def wait_until(self, t: float) -> None:
        """Software paced: wait (sleep, then spin) until :meth:`now` >= ``t``; hardware
        timed: return at once (the next :meth:`read` blocks until the board's sample)."""
        if not self.hardware_timed:
            self._clock.wait_until(t)

    def read(self) -> Measurement:
        """Read the encoder and the gauge channel.

        Software paced: ``read_encoder`` and ``read_analog`` now, ``t`` = :meth:`now`.
        Hardware timed: ``task_read`` of the next sample, blocking until the board took it,
        ``t`` = k * period_s with k the board's sample index (exact, whatever the host's
        timing). When the loop comes late, samples are waiting. The HIL API has no call that
        says how many, so the host clock estimates when each sample arrived: sample k at
        anchor + k * period_s, the anchor taken at every read that blocked (it returned when
        its sample arrived) and lowered by any read that returned earlier than the estimate.
        Every sample that arrived more than a quarter period ago is read in the same
        ``task_read`` call, the newest is returned and the others are counted in
        ``Measurement.overruns`` (a reading is then at most 1.25 periods old). An estimate one
        too high costs a wait of less than a period for that sample, never a wrong time stamp
        or a lost count.
        """
        card = self._require_open("read")
        timing = self._timing
        if timing is not None and timing.running:
            return self._read_task(card, timing)
        try:
            card.read_encoder(self._enc_ch, 1, self._enc_buf)
            card.read_analog(self._ai_ch, 1, self._ai_buf)
        except Exception as exc:
            raise RigError(f"quanser: read failed ({_hil_message(exc)})") from None
        return self._measurement(self.now(), int(self._enc_buf[0]), float(self._ai_buf[0]))

    def write(self, volts: float) -> float:
        """Command ``volts`` at the motor (board output volts / amplifier_gain, clamped);
        returns the voltage at the motor [V] (board output x amplifier_gain).

        With the watchdog armed it is reloaded first (``watchdog_reload``); if it had expired,
        nothing is written: a non-zero voltage raises RigError, 0 V returns 0 (the board holds
        its 0 V expiration state until close).
        """
        card = self._require_open("write")
        v = _check_volts(volts) / self.amplifier_gain
        timing = self._timing
        if timing is not None and timing.watchdog_armed:
            try:
                alive = card.watchdog_reload()
            except Exception as exc:
                raise RigError(f"quanser: watchdog reload failed ({_hil_message(exc)})") from None
            if not alive and v == 0.0:
                return 0.0
            if not alive:
                raise RigError(
                    "quanser: the board's watchdog expired (no write within "
                    f"{timing.watchdog_timeout_s:g} s); the board set the motor output to 0 V "
                    "and refuses writes until the rig is closed"
                )
        self._ao_buf[0] = min(max(v, -self.max_output_V), self.max_output_V)
        try:
            card.write_analog(self._ao_ch, 1, self._ao_buf)
        except Exception as exc:
            raise RigError(f"quanser: write failed ({_hil_message(exc)})") from None
        return float(self._ao_buf[0]) * self.amplifier_gain

    @property
    def amplifier_limit_V(self) -> float:
        """The largest voltage the board can put on the motor [V]: its output range times
        the amplifier gain."""
        return self.max_output_V * self.amplifier_gain

    def close(self) -> None:
        """Write 0 V, end the hardware timing and close the board, every step attempted.

        The steps: 0 V on the motor channel; ``task_stop`` and ``task_delete`` of the
        sampling task; ``watchdog_stop`` and ``watchdog_clear``; 0 V again when the watchdog
        was armed (an expired board refuses the first write, and clearing restores its state
        before the expiry "if possible", says the HIL reference); ``close``. A failing step
        does not skip the others; their errors end in one RigError. A first 0 V write that
        failed is not reported when the second one succeeded.
        """
        card, self._card = self._card, None
        timing, self._timing = self._timing, None
        if card is None:
            return
        zero_errors: list[str] = []
        errors: list[str] = []
        _attempt(zero_errors, "writing 0 V", lambda: self._write_zero(card))
        if timing is not None:
            _end_timing(card, timing, errors)
            if timing.watchdog_armed and _attempt(
                zero_errors,
                "writing 0 V after clearing the watchdog",
                lambda: self._write_zero(card),
            ):
                zero_errors = []
        _attempt(errors, "closing", card.close)
        if zero_errors or errors:
            raise RigError("quanser: close failed (" + "; ".join(zero_errors + errors) + ")")

    @property
    def is_open(self) -> bool:
        """True between a successful open and close."""
        return self._card is not None

    def describe(self) -> dict[str, Any]:
        """Configuration for log headers (with the sampling clock and the watchdog)."""
        timing = self._timing if self.hardware_timed else None
        return {
            "backend": "quanser",
            "board_type": self.board_type,
            "board_id": self.board_id,
            "encoder_channel": int(self._enc_ch[0]),
            "gauge_channel": int(self._ai_ch[0]),
            "motor_channel": int(self._ao_ch[0]),
            "L_link_m": self.L_link,
            "counts_per_rev": self.counts_per_rev,
            "gauge_v_per_inch": self.gauge_v_per_inch,
            "encoder_sign": self.encoder_sign,
            "gauge_sign": self.gauge_sign,
            "amplifier_gain": self.amplifier_gain,
            "max_output_V": self.max_output_V,
            "hardware_timed": timing is not None,
            "sample_clock": "HARDWARE_CLOCK_0" if timing else "host (software paced)",
            "sample_period_s": timing.period_s if timing else None,
            "watchdog_timeout_s": timing.watchdog_timeout_s if timing else None,
            "task_buffer_samples": timing.buffer_samples if timing else None,
        }

    def _read_task(self, card: Any, timing: _HardwareTiming) -> Measurement:
        """The newest sample of the reader task (see :meth:`read`)."""
        called = self._host_time()
        n = timing.samples_to_read(called)
        try:
            got = card.task_read(timing.task, n, timing.analog, timing.encoder, None, None)
        except Exception as exc:
            code = getattr(exc, "error_code", None)
            if is_whole(code) and abs(code) == _QERR_BUFFER_OVERFLOW:
                raise RigError(
                    "quanser: the sampling task's buffer overflowed: the loop fell more than "
                    f"{timing.buffer_samples} samples "
                    f"({timing.buffer_samples * timing.period_s:g} s) behind the board's clock "
                    f"({_hil_message(exc)})"
                ) from None
            raise RigError(f"quanser: read failed ({_hil_message(exc)})") from None
        if got != n:
            raise RigError(
                f"quanser: the sampling task stopped (task_read returned {got} of {n} samples)"
            )
        k = timing.took(n, called, self._host_time())
        counts, volts = int(timing.encoder[n - 1]), float(timing.analog[n - 1])
        return self._measurement(k * timing.period_s, counts, volts, overruns=n - 1)

    def _measurement(self, t: float, counts: int, volts: float, overruns: int = 0) -> Measurement:
        return Measurement(
            t=t,
            encoder_counts=counts,
            gauge_volts=volts,
            theta=self.encoder_sign * counts * self._q,
            alpha=self.gauge_sign * gauge_volts_to_alpha(volts, self.L_link, self.gauge_v_per_inch),
            overruns=overruns,
        )

    def _write_zero(self, card: Any) -> None:
        self._ao_buf[0] = 0.0
        card.write_analog(self._ao_ch, 1, self._ao_buf)

    def _require_open(self, op: str) -> Any:
        if self._card is None:
            raise RigError(f"quanser: {op} on a board that is not open; call open() first")
        return self._card


_HARDWARE_CLOCK_0 = 0
"""``quanser.hardware.Clock.HARDWARE_CLOCK_0`` (t_clock in hil.h): the board's first clock."""

_HIL_INFINITE = 0x7FFFFFFF
"""``quanser.hardware.HIL.INFINITE``: task_start's sample count for "until task_stop"."""

_QERR_BUFFER_OVERFLOW = 111
"""``quanser.common.ErrorCode.BUFFER_OVERFLOW``: a HIL task's buffer overflowed."""

_MIN_PERIOD_S = 1e-5
"""Shortest sample period start_sampling accepts [s] (100 kHz)."""

_MAX_WATCHDOG_S = 1.0
"""Longest sample period and watchdog timeout start_sampling accepts [s]."""

_WAITING_AFTER = 0.25
"""A sample counts as waiting once it arrived this many periods ago (by the host clock)."""

_BLOCKED_AFTER = 0.25
"""A task_read that took this many periods blocked: it returned when its sample arrived."""


@dataclass
class _HardwareTiming:
    """The watchdog and reader task of :meth:`QuanserRig.start_sampling`."""

    period_s: float
    watchdog_timeout_s: float
    buffer_samples: int
    task: Any = None
    watchdog_armed: bool = False
    running: bool = False
    next_index: int = 0
    """Board index of the next unread sample."""
    anchor: float = 0.0
    """Host time at which sample 0 arrived (estimate; sample k arrives k periods later)."""

    def __post_init__(self) -> None:
        self.analog = np.zeros(self.buffer_samples, dtype=np.float64)
        self.encoder = np.zeros(self.buffer_samples, dtype=np.int32)

    def samples_to_read(self, now: float) -> int:
        """1 + the samples already waiting at host time ``now``, at most the buffer."""
        newest = math.floor((now - self.anchor) / self.period_s - _WAITING_AFTER)
        return min(max(1, newest - self.next_index + 1), self.buffer_samples)

    def took(self, n: int, called: float, returned: float) -> int:
        """Account for ``n`` samples read between host times ``called`` and ``returned``;
        the board index of the last of them."""
        k = self.next_index + n - 1
        self.next_index = k + 1
        arrived_by = returned - k * self.period_s  # sample k existed when the read returned
        if returned - called > _BLOCKED_AFTER * self.period_s:
            self.anchor = arrived_by  # it blocked: sample k arrived just then
        else:
            self.anchor = min(self.anchor, arrived_by)
        return k


def _attempt(errors: list[str], what: str, call: Callable[[], Any]) -> bool:
    """Run ``call``; on an error append ``"what: message"`` to ``errors``. True if it ran."""
    try:
        call()
    except Exception as exc:
        errors.append(f"{what}: {_hil_message(exc)}")
        return False
    return True


def _end_timing(card: Any, timing: _HardwareTiming, errors: list[str]) -> None:
    """Stop and delete the reader task, stop and clear the watchdog: what was set up."""
    task = timing.task
    if task is not None:
        if timing.running:
            _attempt(errors, "stopping the sampling task", lambda: card.task_stop(task))
        _attempt(errors, "deleting the sampling task", lambda: card.task_delete(task))
    if timing.watchdog_armed:
        _attempt(errors, "stopping the watchdog", card.watchdog_stop)
        _attempt(errors, "clearing the watchdog", card.watchdog_clear)
