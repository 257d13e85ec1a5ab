"""The hardware interface: a ``Rig`` protocol and two backends (docs/hardware.md).

A rig is opened, read (hub encoder counts -> theta, strain-gauge volts -> alpha by
Appendix A, a time stamp), written (the motor voltage) and closed; it also owns the clock the
runner paces itself by (:meth:`Rig.now`, :meth:`Rig.wait_until`), so the same runner drives

- :class:`SimulatedRig`: the higher-fidelity plant of :mod:`plant.hifi_sim` behind the same
  calls, either in simulated time (``real_time=False``: ``wait_until`` jumps the clock, fast,
  for tests) or paced by the wall clock (``real_time=True``: the plant is integrated up to
  the wall-clock time of every read and write, so computation time really delays the
  voltage);
- :class:`QuanserRig`: a Quanser board (Q2-USB by default) over ``quanser.hardware.HIL``
  from Quanser's QUARC / Quanser SDK Python packages. They are not on PyPI, so the import is
  lazy; without them, opening the rig raises a :class:`RigUnavailableError` saying how to
  install them. A ``hil_factory`` argument replaces the real HIL (tests use a fake).

Every rig is a context manager; closing a rig writes 0 V first. Safety (limits, 0 V on every
exit path, logs) is the runner's job (``tuner.hardware.runner``); a rig refuses non-finite
voltages, clamps to its output range (its :attr:`~Rig.amplifier_limit_V`) and returns the
voltage it applied. After :meth:`~Rig.start_sampling` its watchdog is armed: every write
reloads it, and when the writes stop for longer than the timeout (the controlling process hung
or was killed) the motor goes to 0 V without the program's help (docs/hardware.md, section 5).
"""

from __future__ import annotations

import math
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from plant.errors import ConfigError, RigError, RigUnavailableError
from plant.hifi_sim import HifiPlant, HifiSpec
from plant.parameters import FlexibleLinkParams
from plant.sensors import (
    ENCODER_COUNTS_PER_REV,
    GAUGE_V_PER_INCH,
    Sensors,
    encoder_resolution,
    gauge_volts_to_alpha,
)
from plant.sim_board import BoardState, check_board_file, start_watchdog_process
from plant.validation import is_real, is_whole, positive, real, whole

if TYPE_CHECKING:  # the simulated rig imports the model (CasADi) when it is made
    from plant.assumed_modes import AssumedModesParams

__all__ = [
    "QUANSER_INSTALL_HINT",
    "Measurement",
    "QuanserRig",
    "Rig",
    "RigError",
    "RigUnavailableError",
    "SimulatedRig",
    "WallClock",
]

QUANSER_INSTALL_HINT = (
    "the Python package quanser.hardware is not importable; it is not on PyPI: install "
    "Quanser's QUARC or the Quanser SDK, then the Python packages it ships (the 'quanser' "
    "wheels, installed with pip from the SDK's python folder, see docs/hardware.md), "
    "or use --backend sim"
)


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


class SimulatedRig(_RigBase):
    """The higher-fidelity plant (:mod:`plant.hifi_sim`) behind the :class:`Rig` calls.

    Parameters
    ----------
    params : FlexibleLinkParams or AssumedModesParams, optional
        The simulated plant: design parameters (turned into N assumed modes by ``spec``) or
        an assumed-modes parameter set (default: Table 1).
    spec : HifiSpec, optional
        Modes, sensors, friction, inductance and noise seed (default :class:`HifiSpec`);
        its rate, delay, velocity and filter settings are the controller's business and are
        not used here (the runner has its own).
    real_time : bool
        False (default): simulated time, ``wait_until`` jumps the clock instantly.
        True: wall-clock time; the plant is integrated up to the time of each call.
    output_delay_s : float
        A written voltage reaches the motor this long after the write [s] (default 0),
        e.g. one sample period to emulate a board that updates its outputs at the next tick.
    gauge_length : float, optional
        Link length the Appendix A conversion assumes [m] (default the plant's own).
    max_output_V : float
        The output stage clamps to +-max_output_V [V] (default 10, the Q2-USB DAC range).
    board_file : path, optional
        Keep the amplifier's output in this shared file and enforce the watchdog on it from
        a separate process (:mod:`plant.sim_board`), as a real board does: then a killed
        run is seen to leave 0 V. Without it the watchdog is modelled inside this process
        only (the plant sees 0 V once writes stop for longer than the timeout).

    Notes
    -----
    The watchdog (armed by :meth:`start_sampling`): when no write comes for longer than its
    timeout, the simulated amplifier goes to 0 V from the moment it expired; later writes of
    a non-zero voltage raise :class:`RigError` (a real board holds its expiration state until
    the watchdog is cleared, here: until :meth:`close`).
    """

    hardware_timed = False
    """Paced in software by :meth:`wait_until` (simulated or wall-clock time)."""

    def __init__(
        self,
        params: FlexibleLinkParams | AssumedModesParams | None = None,
        *,
        spec: HifiSpec | None = None,
        real_time: bool = False,
        output_delay_s: float = 0.0,
        gauge_length: float | None = None,
        max_output_V: float = 10.0,
        board_file: str | Path | None = None,
    ) -> None:
        self.spec = HifiSpec() if spec is None else spec
        if not isinstance(self.spec, HifiSpec):
            raise ConfigError(f"spec: expected a HifiSpec, got {type(self.spec).__name__}")
        from plant.assumed_modes import AssumedModesParams

        params = FlexibleLinkParams() if params is None else params
        if isinstance(params, FlexibleLinkParams):
            self.am = self.spec.plant_params(params)
        elif isinstance(params, AssumedModesParams):
            self.am = params
        else:
            raise ConfigError(
                "params: expected FlexibleLinkParams or AssumedModesParams, "
                f"got {type(params).__name__}"
            )
        self.output_delay_s = real("output_delay_s", output_delay_s, lo=0)
        self.max_output_V = positive("max_output_V", max_output_V)
        self.real_time = bool(real_time)
        self.gauge_length = self.am.design.L_link if gauge_length is None else float(gauge_length)
        self.plant = HifiPlant.from_assumed_modes(
            self.am,
            coulomb_Nm=self.spec.coulomb_Nm,
            coulomb_smoothing=self.spec.coulomb_smoothing,
            motor_inductance_H=self.spec.motor_inductance_H,
            gauge_position=self.spec.gauge_position,
        )
        self.sensors = Sensors(self.spec.sensors, self.gauge_length, seed=self.spec.seed)
        self._clock = WallClock()
        self._t = 0.0
        self._volts = 0.0
        self._pending: list[tuple[float, float]] = []
        self._is_open = False
        self.board_file = None if board_file is None else check_board_file(board_file)
        self._board: BoardState | None = None
        self._watcher: subprocess.Popen[bytes] | None = None
        self._watchdog_s = 0.0  # 0: not armed
        self._last_write_t = 0.0
        self.watchdog_expired_at: float | None = None
        """Rig time [s] at which the watchdog set 0 V, or None."""
        self.truth: list[tuple[float, float, float]] = []
        """(t, true alpha, true theta) at every read, for tests and reports."""

    # --- Rig protocol ---------------------------------------------------------------------
    def open(self) -> None:
        """Put the plant at rest at the origin, zero the clock and the noise sequence."""
        self.plant.reset()
        self.sensors.reset()
        self._t = 0.0
        self._volts = 0.0
        self._pending = []
        self.truth = []
        self._watchdog_s, self.watchdog_expired_at = 0.0, None
        if self.real_time and self.plant.is_linear:
            self.plant.prepare_binary()  # no expm inside the real-time loop
        self._clock.start()
        self._is_open = True

    def start_sampling(self, period_s: float, watchdog_timeout_s: float) -> None:
        """Arm the watchdog with ``watchdog_timeout_s`` [s] (pacing stays in software).

        With a ``board_file``, the file is reset to 0 V and a watchdog process is started on
        it (:func:`plant.sim_board.start_watchdog_process`).
        """
        self._require_open("start_sampling")
        positive("period_s", period_s)
        timeout = positive("watchdog_timeout_s", watchdog_timeout_s)
        if self.board_file is not None:
            # the board's watchdog on the board's clock: simulated time unless real_time
            self._board = BoardState(self.board_file, simulated_clock=not self.real_time)
            self._board.arm(timeout, self.now())
            self._watcher = start_watchdog_process(self.board_file)
        self._watchdog_s, self._last_write_t = timeout, self.now()

    @property
    def amplifier_limit_V(self) -> float:
        """The largest voltage this rig can put on the motor [V] (its output clamp)."""
        return self.max_output_V

    def now(self) -> float:
        """Simulated time, or wall-clock seconds since open with ``real_time``."""
        return self._clock.now() if self.real_time else self._t

    def wait_until(self, t: float) -> None:
        """Simulated time: jump to ``t``; real time: wait for it."""
        if self.real_time:
            self._clock.wait_until(t)
        elif t > self._t:
            self._t = float(t)

    def read(self) -> Measurement:
        """Integrate the plant up to now and sample the sensors."""
        self._require_open("read")
        t = self.now()
        self._advance_to(t)
        if self._board is not None:
            self._board.tick(t)
        y = self.plant.outputs()
        # The gauge reads root strain (calibrated on mode 1), not the tip angle.
        r = self.sensors.read(self.plant.gauge_alpha(), float(y[1]))
        self.truth.append((t, float(y[0]), float(y[1])))
        return Measurement(
            t=t,
            encoder_counts=r.encoder_counts,
            gauge_volts=r.gauge_volts,
            theta=r.theta,
            alpha=r.alpha,
        )

    def write(self, volts: float) -> float:
        """Hold ``volts`` on the motor from now (+ output_delay_s), clamped to the output
        range, and reload the watchdog; returns the voltage applied [V].

        Raises
        ------
        RigError
            A non-finite voltage, or a non-zero one after the watchdog expired.
        """
        self._require_open("write")
        v = min(max(_check_volts(volts), -self.max_output_V), self.max_output_V)
        t = self.now()
        self._advance_to(t)
        if self._board is not None:
            self._check_watcher(v)
            if not self._board.write(v, t):
                self._expire(t)
        if self.watchdog_expired_at is not None:
            if v == 0.0:
                return 0.0
            raise RigError(
                f"write: the watchdog expired at t = {self.watchdog_expired_at:.4f} s (no write "
                f"for {self._watchdog_s * 1e3:g} ms); the amplifier is held at 0 V until the "
                "rig is closed"
            )
        self._last_write_t = t
        if self.output_delay_s == 0.0:
            self._volts = v
        else:
            self._pending.append((t + self.output_delay_s, v))
        return v

    def close(self) -> None:
        """0 V from now on, watchdog stopped; the rig must be opened again to be used."""
        if self._is_open:
            self._advance_to(self.now())
            self._volts = 0.0
            self._pending = []
        self._is_open = False
        self._watchdog_s = 0.0
        board, watcher, self._board, self._watcher = self._board, self._watcher, None, None
        if board is not None:
            board.stop()
            board.close()
        if watcher is not None:
            try:
                watcher.wait(timeout=2.0)  # it exits within a poll of the stopped record
            except subprocess.TimeoutExpired:  # pragma: no cover - a stuck watcher
                watcher.kill()

    def describe(self) -> dict[str, Any]:
        """Configuration for log headers."""
        return {
            "backend": "sim",
            "real_time": self.real_time,
            "n_modes": self.am.n_modes,
            "EI_Nm2": self.am.EI,
            "modal_damping": self.am.modal_damping,
            "plant_parameters": self.am.design.to_dict(),
            "hifi": self.spec.to_dict(),
            "output_delay_s": self.output_delay_s,
            "gauge_length_m": self.gauge_length,
            "amplifier_limit_V": self.amplifier_limit_V,
            "watchdog_timeout_s": self._watchdog_s or None,
            "board_file": None if self.board_file is None else str(self.board_file),
        }

    # --- helpers --------------------------------------------------------------------------
    @property
    def applied_voltage(self) -> float:
        """The voltage on the motor right now [V]."""
        return self._volts

    def true_outputs(self) -> np.ndarray:
        """True [alpha, theta, alpha_dot, theta_dot] at the plant's time."""
        return self.plant.outputs()

    def _check_watcher(self, volts: float) -> None:
        """Refuse a non-zero ``volts`` once the board's watchdog process is gone while the
        board runs: nothing would set 0 V should this process die (0 V is still written)."""
        watcher = self._watcher
        if watcher is None or volts == 0.0 or watcher.poll() is None:
            return
        if self._board is not None and self._board.snapshot().expired:
            return  # it exited because it fired: the write below reports that
        raise RigError(
            f"write: the board's watchdog process (pid {watcher.pid}) ended with code "
            f"{watcher.returncode} while the board runs: nothing guards the amplifier; "
            "stopping at 0 V"
        )

    def _require_open(self, op: str) -> None:
        if not self._is_open:
            raise RigError(f"{op}: the simulated rig is not open; call open() first")

    def _advance_to(self, t: float) -> None:
        """Integrate from the plant's time to ``t``: delayed writes on the way, and 0 V from
        the moment the watchdog expires when the last write is older than its timeout."""
        if (
            self._watchdog_s
            and self.watchdog_expired_at is None
            and t - self._last_write_t > self._watchdog_s
        ):
            t_expired = self._last_write_t + self._watchdog_s
            self._integrate_to(max(t_expired, self.plant.t))
            self._expire(t_expired)
        self._integrate_to(t)

    def _expire(self, t: float) -> None:
        """The watchdog fired at ``t``: 0 V, pending writes dropped."""
        self._volts, self._pending = 0.0, []
        if self.watchdog_expired_at is None:
            self.watchdog_expired_at = float(t)

    def _integrate_to(self, t: float) -> None:
        """Integrate from the plant's time to ``t``, applying delayed writes on the way."""
        while self._pending and self._pending[0][0] <= t:
            t_eff, v = self._pending.pop(0)
            self.plant.advance(t_eff - self.plant.t, self._volts)
            self._volts = v
        self.plant.advance(t - self.plant.t, self._volts)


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

        Notes
        -----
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
        a task buffer (no call returns it; :meth:`read` estimates it from the host clock);
        whether the first sample is taken at ``task_start`` or a period later (the estimate
        assumes the later); whether a Q2-USB supports the analog expiration state (if it
        does not, this method raises).
        """
        card = self._require_open("start_sampling")
        if self._timing is not None:
            raise RigError("quanser: start_sampling was already called on this board")
        period = real("period_s", period_s, lo=_MIN_PERIOD_S, hi=_MAX_WATCHDOG_S)
        timeout = real("watchdog_timeout_s", watchdog_timeout_s, lo=2 * period, hi=_MAX_WATCHDOG_S)
        timing = _HardwareTiming(period, timeout, math.ceil(timeout / period - 1e-9) + 2)
        self._timing = timing
        step = "setting the watchdog's 0 V expiration state on the motor channel"
        try:
            card.watchdog_set_analog_expiration_state(self._ao_ch, 1, np.zeros(1))
            step = "creating the hardware-timed reader task"
            timing.task = card.task_create_reader(
                timing.buffer_samples, self._ai_ch, 1, self._enc_ch, 1, None, 0, None, 0
            )
            step = "starting the watchdog"
            card.watchdog_start(timeout)
            timing.watchdog_armed = True
            step = "starting the reader task on HARDWARE_CLOCK_0"
            card.task_start(timing.task, _HARDWARE_CLOCK_0, 1.0 / period, _HIL_INFINITE)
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
        timing.running = True
        timing.anchor = self._host_time() + period  # sample 0 at the latest a period on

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
