"""The simulated rig: the higher-fidelity plant of :mod:`plant.hifi_sim` behind the
:class:`~plant.rig.base.Rig` calls (docs/hardware.md)."""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from plant.errors import ConfigError, RigError
from plant.hifi_sim import HifiPlant, HifiSpec
from plant.parameters import FlexibleLinkParams
from plant.rig.base import Measurement, WallClock, _check_volts, _RigBase
from plant.sensors import Sensors
from plant.sim_board import BoardState, check_board_file, start_watchdog_process
from plant.validation import positive, real

if TYPE_CHECKING:  # the model (CasADi) is imported when a simulated rig is made
    from plant.assumed_modes import AssumedModesParams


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
