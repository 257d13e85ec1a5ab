"""Drive any :class:`plant.rig.Rig` at a fixed rate with a tuned law, safely, and log it.

The loop (one iteration per tick t_k = k / rate on the rig's clock):

1. wait for the tick, read the rig (theta from the encoder, alpha from the gauge);
2. stop if |alpha| or |theta| is beyond its limit (before anything is written);
3. velocities from the derivative filters, V_cmd and the clamp, all by
   :class:`plant.hifi_sim.SampledController` (the one implementation of the sampled law,
   which :func:`plant.hifi_sim.simulate_high_fidelity` also steps and the tuner's sampled
   loop model is built from);
4. ``step`` experiment: V_cmd = K . e with e = [alpha, theta - theta_d, alpha_dot,
   theta_dot] (the gains file's law); ``pulse`` experiment: an open-loop voltage doublet then
   0 V (a free-oscillation segment for ``cltune identify``);
5. V_applied = clip(V_cmd, +-voltage_limit_V), write it, log the sample;
6. count a missed deadline when the iteration ends after the next tick; stop when more than
   ``max_deadline_misses`` were missed.

Whatever ends the loop - the end of the record, a limit, a missed-deadline budget, a rig
fault or any other exception, Ctrl-C or SIGTERM - the runner writes 0 V (retrying once), logs
that write as the last row (phase ``stop``), and closes the rig; signals are deferred while it
does so. Then the log is written atomically (``log.csv``: ``#`` metadata lines, a header row,
one row per sample), the exact metrics of the record (``tuner.sim.metrics.step_metrics``) go to
``metrics.json`` next to the prediction of the sampled 3-mode loop model
(:func:`tuner.sim.sampled_loop.simulate_sampled`), and ``compare.png`` overlays the two.

A step run that reaches its end gets a verdict from its metrics (:func:`step_verdict`):
settled only if the tip stays inside the 2 % band for at least ``settle_hold_s`` (0.5 s)
before the record ends (:mod:`tuner.sim.metrics`); otherwise ``not settled``, or ``limit
cycle`` when the last second still oscillates with the voltage saturated more than 10 % of
it. Either is never reported as ``completed``.

Exit codes (:data:`EXIT_CODES`): 0 completed (and, for a step, settled), 3 limit tripped,
4 missed-deadline budget exceeded, 5 fault, 6 not settled or limit cycle, 130 interrupted
(Ctrl-C or SIGTERM). Bad input is refused before the rig is opened (``ConfigError``, exit 2
from the CLI).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import atomic_write_json, atomic_write_text
from plant.errors import ConfigError
from plant.hifi_sim import HifiPlant, SampledController
from plant.rig import Rig
from tuner.control.gains_file import LoadedGains
from tuner.sim.metrics import (
    DEFAULT_SETTLE_HOLD_S,
    METRIC_NAMES,
    StepMetrics,
    step_metrics,
    step_metrics_batch,
)

__all__ = [
    "EXIT_CODES",
    "EXIT_DEADLINE",
    "EXIT_FAULT",
    "EXIT_INTERRUPTED",
    "EXIT_LIMIT",
    "EXIT_NOT_SETTLED",
    "EXIT_OK",
    "EXPERIMENTS",
    "LIMIT_CYCLE_SATURATED_FRACTION",
    "LIMIT_CYCLE_WINDOW_S",
    "LOG_COLUMNS",
    "LOG_FORMAT",
    "PREDICTION_MODES",
    "RAN_TO_END",
    "Prediction",
    "RigLog",
    "RunResult",
    "RunSpec",
    "log_metrics",
    "plot_compare",
    "predict",
    "read_log",
    "run_rig",
    "step_verdict",
]

EXIT_OK = 0
EXIT_LIMIT = 3
EXIT_DEADLINE = 4
EXIT_FAULT = 5
EXIT_NOT_SETTLED = 6
EXIT_INTERRUPTED = 130
EXIT_CODES: dict[str, int] = {
    "completed": EXIT_OK,
    "limit": EXIT_LIMIT,
    "deadline": EXIT_DEADLINE,
    "fault": EXIT_FAULT,
    "not settled": EXIT_NOT_SETTLED,
    "limit cycle": EXIT_NOT_SETTLED,
    "interrupted": EXIT_INTERRUPTED,
}
"""Run status -> process exit code."""

RAN_TO_END: frozenset[str] = frozenset({"completed", "not settled", "limit cycle"})
"""Statuses of a run that reached the end of its record (the others were stopped early)."""

LIMIT_CYCLE_WINDOW_S = 1.0
"""A step that is not settled is a limit cycle when, over the last this-many seconds [s] ..."""

LIMIT_CYCLE_SATURATED_FRACTION = 0.10
"""... it still oscillates with the voltage saturated more than this fraction of them [-]."""

PREDICTION_MODES = 3
"""Link modes of the sampled loop model that predicts a step run."""

EXPERIMENTS: tuple[str, ...] = ("step", "pulse")
LOG_FORMAT = "cltune rig log, format 1"
LOG_COLUMNS: tuple[str, ...] = (
    "t",
    "theta",
    "alpha",
    "V_cmd",
    "V_applied",
    "loop_time",
    "theta_dot_est",
    "alpha_dot_est",
    "encoder_counts",
    "gauge_V",
    "phase",
)
"""Log columns: t [s since the first sample], theta, alpha [rad], V_cmd, V_applied [V],
loop_time [s, read to write on the wall clock], velocity estimates [rad/s], raw encoder
counts, raw gauge volts, and the phase (control | rest | pulse | free | stop)."""

Progress = Callable[[str], None]


def _positive(name: str, value: Any, flag: str | None = None) -> float:
    label = flag or name
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating):
        raise ConfigError(f"{label}: expected a number, got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{label}: must be finite and > 0, got {value!r}")
    return float(value)


@dataclass(frozen=True, kw_only=True)
class RunSpec:
    """A rig experiment and its safety limits.

    Attributes
    ----------
    rate_hz : float
        Loop rate [Hz] (default 1000), between 10 and 20000.
    duration : float
        Length of the experiment [s] (default 4).
    theta_d : float
        Step set-point [rad] (default 50 deg); must lie inside the hub limit.
    experiment : str
        ``"step"`` (closed loop, default) or ``"pulse"`` (open loop, for identification:
        0 V for ``pulse_start``, then every ``pulse_period`` a voltage doublet +-pulse_V of
        two halves of ``pulse_width``, alternating in sign so the hub does not walk away,
        each followed by 0 V: a free-oscillation segment).
    pulse_V : float
        Doublet amplitude [V] (default 1.5), at most the gains file's voltage limit.
    pulse_width : float
        Length of each half of a doublet [s] (default 0.1).
    pulse_start : float
        Rest before the first doublet [s] (default 0.2).
    pulse_period : float
        Time from one doublet to the next [s] (default 1.0); at least 2 pulse_width + 0.3 s
        so every free segment shows a few oscillation cycles.
    alpha_limit : float
        Stop when |alpha| exceeds this [rad] (default 20 deg).
    theta_limit : float
        Stop when |theta| exceeds this [rad] (default 100 deg).
    max_deadline_misses : int
        Stop when more iterations than this end after the next tick (default 50).
    filter_cutoff, filter_damping : float
        Derivative filter [rad/s] and [-] (default 2 pi 50, 0.9).
    """

    rate_hz: float = 1000.0
    duration: float = 4.0
    theta_d: float = math.radians(50.0)
    experiment: str = "step"
    pulse_V: float = 1.5
    pulse_width: float = 0.1
    pulse_start: float = 0.2
    pulse_period: float = 1.0
    alpha_limit: float = math.radians(20.0)
    theta_limit: float = math.radians(100.0)
    max_deadline_misses: int = 50
    filter_cutoff: float = 2.0 * math.pi * 50.0
    filter_damping: float = 0.9

    def __post_init__(self) -> None:
        for name in (
            "rate_hz",
            "duration",
            "pulse_V",
            "pulse_width",
            "pulse_period",
            "alpha_limit",
            "theta_limit",
            "filter_cutoff",
            "filter_damping",
        ):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        if not 10.0 <= self.rate_hz <= 20000.0:
            raise ConfigError(f"rate_hz: must be between 10 and 20000 Hz, got {self.rate_hz:g}")
        if self.duration * self.rate_hz < 2:
            raise ConfigError(
                f"duration: must cover at least 2 samples at {self.rate_hz:g} Hz, "
                f"got {self.duration:g} s"
            )
        if self.experiment not in EXPERIMENTS:
            raise ConfigError(
                f"experiment: expected one of {', '.join(EXPERIMENTS)}, got {self.experiment!r}"
            )
        th = self.theta_d
        if isinstance(th, bool) or not isinstance(th, int | float) or not math.isfinite(th):
            raise ConfigError(f"theta_d: expected a finite number, got {th!r}")
        object.__setattr__(self, "theta_d", float(th))
        if self.experiment == "step" and th == 0.0:
            raise ConfigError("theta_d: a step experiment needs a non-zero set-point, got 0")
        if abs(th) >= self.theta_limit:
            raise ConfigError(
                f"theta_d: the set-point {math.degrees(th):g} deg must lie inside the hub "
                f"limit {math.degrees(self.theta_limit):g} deg"
            )
        ps = self.pulse_start
        if (
            isinstance(ps, bool)
            or not isinstance(ps, int | float)
            or not (math.isfinite(ps) and ps >= 0)
        ):
            raise ConfigError(f"pulse_start: must be finite and >= 0, got {ps!r}")
        object.__setattr__(self, "pulse_start", float(ps))
        if self.pulse_period < 2 * self.pulse_width + 0.3:
            raise ConfigError(
                f"pulse_period: must be >= 2 pulse_width + 0.3 s = "
                f"{2 * self.pulse_width + 0.3:g} s (room for a free segment), "
                f"got {self.pulse_period:g}"
            )
        if self.experiment == "pulse" and ps + 2 * self.pulse_width + 0.3 > self.duration:
            raise ConfigError(
                f"duration: the pulse experiment needs at least pulse_start + 2 pulse_width "
                f"+ 0.3 s = {ps + 2 * self.pulse_width + 0.3:g} s (one doublet and a free "
                f"segment), got {self.duration:g}"
            )
        m = self.max_deadline_misses
        if isinstance(m, bool) or not isinstance(m, int) or m < 0:
            raise ConfigError(f"max_deadline_misses: expected an integer >= 0, got {m!r}")
        if self.filter_cutoff >= math.pi * self.rate_hz:
            raise ConfigError(
                f"filter_cutoff: must be below the Nyquist frequency {self.rate_hz / 2:g} Hz "
                f"({math.pi * self.rate_hz:.4g} rad/s) at {self.rate_hz:g} Hz, got "
                f"{self.filter_cutoff / (2 * math.pi):.4g} Hz; lower it or raise the rate"
            )

    @property
    def period(self) -> float:
        """1 / rate_hz [s]."""
        return 1.0 / self.rate_hz

    @property
    def n_samples(self) -> int:
        """Samples of the record, round(duration * rate) + 1 (t = 0 .. duration)."""
        return round(self.duration * self.rate_hz) + 1

    def pulse_voltage(self, t: float) -> tuple[float, str]:
        """(voltage, phase) of the pulse experiment at time ``t`` [s]."""
        t = t + 1e-9  # time stamps carry rounding: a tick at 0.3 s may read 0.29999999999999998
        if t < self.pulse_start:
            return 0.0, "rest"
        j, tau = divmod(t - self.pulse_start, self.pulse_period)
        sign = 1.0 if int(j) % 2 == 0 else -1.0
        if tau < self.pulse_width:
            return sign * self.pulse_V, "pulse"
        if tau < 2.0 * self.pulse_width:
            return -sign * self.pulse_V, "pulse"
        return 0.0, "free"

    def to_dict(self) -> dict[str, Any]:
        """Header form (degrees at the edge, with the _deg suffix)."""
        d: dict[str, Any] = {
            "experiment": self.experiment,
            "rate_hz": self.rate_hz,
            "duration_s": self.duration,
            "theta_d_deg": math.degrees(self.theta_d),
            "alpha_limit_deg": math.degrees(self.alpha_limit),
            "theta_limit_deg": math.degrees(self.theta_limit),
            "max_deadline_misses": self.max_deadline_misses,
            "filter_cutoff_rad_s": self.filter_cutoff,
            "filter_damping": self.filter_damping,
        }
        if self.experiment == "pulse":
            d |= {
                "pulse_V": self.pulse_V,
                "pulse_width_s": self.pulse_width,
                "pulse_start_s": self.pulse_start,
                "pulse_period_s": self.pulse_period,
            }
        return d


def _status_words(status: str) -> str:
    """The status as it reads after "run": 'limit cycle' -> 'ended in a limit cycle'."""
    return "ended in a limit cycle" if status == "limit cycle" else status


@dataclass
class RunResult:
    """What a rig run did.

    Attributes
    ----------
    status : str
        ``completed``, ``not settled``, ``limit cycle`` (a step that ran to its end but did
        not settle, see :func:`step_verdict`), ``limit``, ``deadline``, ``fault`` or
        ``interrupted``.
    exit_code : int
        :data:`EXIT_CODES` of the status.
    message : str
        One line saying why the run ended.
    samples : int
        Control samples logged (the final ``stop`` row not counted).
    stop_written : bool
        True when the final 0 V write succeeded.
    timing : dict
        Loop-timing statistics (see :func:`_timing`).
    metrics : dict or None
        Exact metrics of the logged step (``step`` experiments with >= 2 samples).
    predicted : dict or None
        The sampled 3-mode loop model's metrics for the same experiment.
    files : dict
        Paths written.
    """

    status: str
    exit_code: int
    message: str
    samples: int
    stop_written: bool
    timing: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] | None = None
    predicted: dict[str, Any] | None = None
    files: dict[str, str] = field(default_factory=dict)

    def summary(self) -> str:
        """A few lines for the terminal."""
        lines = [f"run {_status_words(self.status)} (exit {self.exit_code}): {self.message}"]
        tm = self.timing
        if tm.get("loop_time_mean_ms") is not None:
            lines.append(
                f"loop timing ({tm['pacing']}): mean {tm['loop_time_mean_ms']:.3f} ms, "
                f"max {tm['loop_time_max_ms']:.3f} ms, p99 {tm['loop_time_p99_ms']:.3f} ms; "
                f"period mean {tm['period_mean_ms']:.4f} ms, max {tm['period_max_ms']:.4f} ms; "
                f"{tm['deadline_misses']} missed deadline(s)"
            )
        if self.metrics:
            m, p = self.metrics, self.predicted or {}
            if self.status not in RAN_TO_END:
                lines.append(
                    "(measured metrics cover only the record up to the stop; the prediction "
                    "is the full experiment)"
                )
            lines.append(
                f"metric                      measured    predicted (sampled "
                f"{PREDICTION_MODES}-mode loop)"
            )
            for key, label in (
                ("settling_time_s", "settling time [s]"),
                ("overshoot_pct", "overshoot [%]"),
                ("peak_tip_deflection_deg", "peak |alpha| [deg]"),
                ("peak_command_V", "peak |V_cmd| [V]"),
                ("saturated_fraction", "time saturated [-]"),
            ):
                lines.append(f"{label:<26}  {m[key]:>9.4g}    {p.get(key, math.nan):>9.4g}")
        return "\n".join(lines)


class _Terminated(BaseException):
    """Raised in the loop by the SIGTERM handler (a BaseException, like KeyboardInterrupt)."""


class _LimitTrip(Exception):
    pass


class _DeadlineBudget(Exception):
    pass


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
def _signals_deferred(received: list[str]) -> Iterator[None]:
    """While the rig is being stopped, Ctrl-C and SIGTERM are recorded, not raised."""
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


class _Log:
    """Rows kept in memory during the run (no file I/O in the real-time loop)."""

    def __init__(self, capacity: int) -> None:
        self.num = np.full((capacity, 10), np.nan)
        self.phase: list[str] = []
        self.n = 0

    def add(self, row: tuple[float, ...], phase: str) -> None:
        if self.n == self.num.shape[0]:
            self.num = np.vstack([self.num, np.full_like(self.num, np.nan)])
        self.num[self.n] = row
        self.phase.append(phase)
        self.n += 1

    def column(self, name: str) -> np.ndarray:
        return self.num[: self.n, LOG_COLUMNS.index(name)]


def _header(
    loaded: LoadedGains, spec: RunSpec, rig: Rig, extra: dict[str, Any] | None
) -> dict[str, Any]:
    try:
        version = metadata.version("cltune")
    except metadata.PackageNotFoundError:
        version = "unknown"
    try:
        rig_info = rig.describe()
    except Exception as exc:  # a description is not worth failing a run for
        rig_info = {"describe_failed": str(exc)}
    return {
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "cltune_version": version,
        "rig": rig_info,
        "run": spec.to_dict(),
        "gains": loaded.gains.to_dict(),
        "K": loaded.K.tolist(),
        "law": "V = clip(K . [alpha, theta - theta_d, alpha_dot, theta_dot], +-voltage_limit_V)",
        "friction": loaded.friction,
        "voltage_limit_V": loaded.voltage_limit_V,
        "nominal_parameters": loaded.params.to_dict(),
        **(extra or {}),
    }


def _timing(log: _Log, misses: int, real_time: bool) -> dict[str, Any]:
    """Loop time (read to write, wall clock) and period statistics of the control rows."""
    ctrl = np.array([p != "stop" for p in log.phase], dtype=bool)
    lt = log.column("loop_time")[ctrl]
    t = log.column("t")[ctrl]
    out: dict[str, Any] = {
        "pacing": "real time" if real_time else "simulated time",
        "deadline_misses": int(misses),
        "samples": int(ctrl.sum()),
    }
    if lt.size:
        out |= {
            "loop_time_mean_ms": float(np.mean(lt) * 1e3),
            "loop_time_max_ms": float(np.max(lt) * 1e3),
            "loop_time_p99_ms": float(np.percentile(lt, 99) * 1e3),
        }
    if t.size >= 2:
        dt = np.diff(t)
        out |= {
            "period_mean_ms": float(np.mean(dt) * 1e3),
            "period_std_ms": float(np.std(dt) * 1e3),
            "period_max_ms": float(np.max(dt) * 1e3),
        }
    else:
        out |= {"period_mean_ms": math.nan, "period_std_ms": math.nan, "period_max_ms": math.nan}
    if "loop_time_mean_ms" not in out:
        out |= {"loop_time_mean_ms": None, "loop_time_max_ms": None, "loop_time_p99_ms": None}
    return out


def _format_log(header: dict[str, Any], log: _Log) -> str:
    buf = io.StringIO()
    buf.write(f"# {LOG_FORMAT}\n")
    for key, value in header.items():
        buf.write(f"# {key}: {json.dumps(_plain(value), allow_nan=True)}\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(LOG_COLUMNS)
    for i in range(log.n):
        row = log.num[i]
        cells = [repr(float(v)) if np.isfinite(v) else "nan" for v in row]
        cells[LOG_COLUMNS.index("encoder_counts")] = (
            str(int(row[8])) if np.isfinite(row[8]) else "nan"
        )
        w.writerow([*cells, log.phase[i]])
    return buf.getvalue()


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def run_rig(
    rig: Rig,
    loaded: LoadedGains,
    spec: RunSpec,
    out: str | Path,
    *,
    progress: Progress = lambda _: None,
    header_extra: dict[str, Any] | None = None,
) -> RunResult:
    """Run one experiment on ``rig`` with the law of ``loaded``; write the log and reports.

    Parameters
    ----------
    rig : Rig
        Not yet opened; the runner opens it and always closes it.
    loaded : LoadedGains
        The gains file (K, voltage limit, nominal parameters for the prediction).
    spec : RunSpec
        Experiment and limits.
    out : path
        Folder for ``log.csv``, ``metrics.json`` and ``compare.png`` (created).
    progress : callable
        Called with a line of text about once per second of experiment time.
    header_extra : dict, optional
        More ``#`` metadata for the log header.

    Returns
    -------
    RunResult

    Raises
    ------
    ConfigError
        The voltage limit of ``loaded`` is below the pulse amplitude, or ``out`` cannot be
        created (nothing has touched the rig then).
    RigError
        The rig could not be opened (nothing has run).
    """
    if not isinstance(spec, RunSpec):
        raise ConfigError(f"spec: expected a RunSpec, got {type(spec).__name__}")
    v_max = float(loaded.voltage_limit_V)
    if spec.experiment == "pulse" and spec.pulse_V > v_max:
        raise ConfigError(
            f"pulse_V: must not exceed the gains file's voltage_limit_V {v_max:g} V, "
            f"got {spec.pulse_V:g} V"
        )
    out = Path(out)
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"out: cannot create folder {out} ({exc.strerror})") from None
    header = _header(loaded, spec, rig, header_extra)
    period = spec.period
    last_index = spec.n_samples - 1
    log = _Log(spec.n_samples + 1)
    ctrl = SampledController(
        loaded.K,
        theta_d=spec.theta_d,
        v_max=v_max,
        dt=period,
        cutoff=spec.filter_cutoff,
        damping=spec.filter_damping,
    )
    real_time = bool(getattr(rig, "real_time", True))

    with _terminate_as_exception():
        try:
            rig.open()  # a failure propagates: nothing has been written to the motor yet
        except BaseException as exc:
            if created:
                with contextlib.suppress(OSError):
                    out.rmdir()  # leave no empty output folder behind
            if isinstance(exc, _Terminated):
                _safe_close(rig)
                raise KeyboardInterrupt(f"{exc} while opening the rig") from None
            raise
        status, message = "completed", f"completed {spec.duration:g} s"
        misses = 0
        last_theta = last_alpha = math.nan
        t_start = 0.0
        t_last = 0.0
        try:
            t_start = rig.now()
            k = 0
            next_report = 1.0
            while k <= last_index:
                rig.wait_until(t_start + k * period)
                w0 = time.perf_counter()
                m = rig.read()
                t = m.t - t_start
                theta, alpha = float(m.theta), float(m.alpha)
                t_last, last_theta, last_alpha = t, theta, alpha
                if not (math.isfinite(theta) and math.isfinite(alpha)):
                    raise ValueError(f"non-finite measurement theta={theta!r}, alpha={alpha!r}")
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
                log.add(
                    (
                        t,
                        theta,
                        alpha,
                        v_cmd,
                        v_app,
                        loop_time,
                        theta_dot,
                        alpha_dot,
                        m.encoder_counts,
                        m.gauge_volts,
                    ),
                    phase,
                )
                if t >= next_report:
                    progress(f"rig: t = {t:.1f} / {spec.duration:g} s")
                    next_report += 1.0
                k += 1
                now = rig.now()
                if now > t_start + k * period:
                    misses += 1
                    if misses > spec.max_deadline_misses:
                        raise _DeadlineBudget(
                            f"missed {misses} deadlines (budget {spec.max_deadline_misses}) "
                            f"at {spec.rate_hz:g} Hz; last iteration took "
                            f"{loop_time * 1e3:.3f} ms against a {period * 1e3:.3f} ms period"
                        )
                    # Keep the time grid: skip the ticks that have already passed.
                    k = math.floor((now - t_start) / period) + 1
            # Normal end: hold the last voltage for its full period, then stop.
            rig.wait_until(t_start + k * period)
        except _LimitTrip as exc:
            status, message = "limit", str(exc)
        except _DeadlineBudget as exc:
            status, message = "deadline", str(exc)
        except KeyboardInterrupt:
            status, message = "interrupted", f"interrupted (Ctrl-C) at t = {t_last:.3f} s"
        except _Terminated as exc:
            status, message = "interrupted", f"interrupted ({exc}) at t = {t_last:.3f} s"
        except Exception as exc:
            status = "fault"
            message = f"fault at t = {t_last:.3f} s: {_one_line(exc)}"
        finally:
            received: list[str] = []
            with _signals_deferred(received):
                stop_written, stop_note = _safe_stop(rig)
                try:
                    t_stop = rig.now() - t_start
                except Exception:
                    t_stop = t_last
                log.add(
                    (
                        max(t_stop, t_last),
                        last_theta,
                        last_alpha,
                        0.0,
                        0.0 if stop_written else math.nan,
                        math.nan,
                        math.nan,
                        math.nan,
                        math.nan,
                        math.nan,
                    ),
                    "stop",
                )
                close_note = _safe_close(rig)
            if received and status == "completed":
                status, message = "interrupted", f"interrupted ({received[0]}) while stopping"
            if stop_note:
                message += f"; {stop_note}"
                if status == "completed":
                    status = "fault"
            if close_note:
                message += f"; {close_note}"
                if status == "completed":
                    status = "fault"
    exit_code = EXIT_CODES[status]
    return _finish(
        out,
        header,
        log,
        loaded,
        spec,
        status=status,
        exit_code=exit_code,
        message=message,
        misses=misses,
        real_time=real_time,
        stop_written=stop_written,
    )


def _one_line(exc: BaseException) -> str:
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
    try:
        rig.close()
        return ""
    except BaseException as exc:
        return f"closing the rig failed ({_one_line(exc)})"


def _alternations(x: np.ndarray, level: float) -> int:
    """How often x swings from above +level to below -level or back (samples with
    |x| <= level are skipped: a hysteresis, so noise about 0 does not count)."""
    side = np.sign(x[np.abs(x) > level])
    return int(np.count_nonzero(np.diff(side)))


def step_verdict(
    t: np.ndarray,
    tip: np.ndarray,
    theta_d: float,
    *,
    alpha: np.ndarray,
    v_cmd: np.ndarray,
    v_max: float,
    band: float = 0.02,
    settle_hold_s: float = DEFAULT_SETTLE_HOLD_S,
) -> tuple[str, str]:
    """Whether a step record that ran to its end settled: (status, one-line reason).

    ``completed``: the tip settled by the hold rule of :mod:`tuner.sim.metrics` (inside the
    band from the settling time on, for at least ``settle_hold_s`` before the record
    ends). Otherwise ``limit cycle`` when, over the last :data:`LIMIT_CYCLE_WINDOW_S` of
    the record, it still oscillates (the tip error swings across the band from one side
    to the other, or the command from +v_max to -v_max, at least twice) with the command
    saturated (|V_cmd| > v_max) more than :data:`LIMIT_CYCLE_SATURATED_FRACTION` of the
    samples; else ``not settled``.

    Parameters
    ----------
    t : ndarray, (m,)
        Sample times [s], m >= 2.
    tip, alpha : ndarray, (m,)
        Measured tip angle theta + alpha and tip deflection [rad].
    theta_d : float
        Set-point [rad], non-zero.
    v_cmd : ndarray, (m,)
        Commanded voltage before the clamp [V].
    v_max : float
        Voltage limit [V], > 0.
    band : float
        Settling band as a fraction of |theta_d| [-] (default 0.02).
    settle_hold_s : float
        Least time inside the band before the end [s] (default 0.5).

    Returns
    -------
    status : str
        ``completed``, ``not settled`` or ``limit cycle`` (keys of :data:`EXIT_CODES`).
    reason : str
        One line saying why (without the status words).

    Raises
    ------
    ConfigError
        As :func:`tuner.sim.metrics.step_metrics`.
    """
    t = np.asarray(t, dtype=float)
    tip = np.asarray(tip, dtype=float)
    v_cmd = np.asarray(v_cmd, dtype=float)
    m = step_metrics(
        t,
        tip,
        theta_d,
        alpha=alpha,
        v_cmd=v_cmd,
        v_max=v_max,
        band=band,
        settle_hold_s=settle_hold_s,
    )
    band_pct = f"{band * 100:g} %"
    if math.isfinite(m.settling_time_s):
        return (
            "completed",
            f"settled at t = {m.settling_time_s:.3f} s ({band_pct} band, held "
            f"{t[-1] - m.settling_time_s:.3g} s >= {settle_hold_s:g} s)",
        )
    tol = band * abs(theta_d)
    err = tip - theta_d
    window = t >= t[-1] - LIMIT_CYCLE_WINDOW_S
    span = float(t[-1] - t[window][0])
    saturated = float(np.mean(np.abs(v_cmd[window]) > v_max))
    swings = max(_alternations(err[window], tol), _alternations(v_cmd[window], v_max))
    lo, hi = np.degrees(np.nanmin(err[window])), np.degrees(np.nanmax(err[window]))
    if swings >= 2 and saturated > LIMIT_CYCLE_SATURATED_FRACTION:
        return (
            "limit cycle",
            f"over the last {span:.3g} s the tip error still swings "
            f"{lo:+.3g} .. {hi:+.3g} deg about the set-point with the voltage saturated "
            f"{saturated:.0%} of the time: these gains do not settle this loop",
        )
    outside = np.flatnonzero(~(np.abs(err) <= tol))
    if not outside.size:
        return (
            "not settled",
            f"the tip stayed inside the {band_pct} band, but the record "
            f"({t[-1] - t[0]:.3g} s) is shorter than the {settle_hold_s:g} s hold",
        )
    return (
        "not settled",
        f"the tip did not stay inside the {band_pct} band for {settle_hold_s:g} s "
        f"before the end (last outside at t = {t[outside[-1]]:.3f} s; tip error "
        f"{lo:+.3g} .. {hi:+.3g} deg over the last {span:.3g} s)",
    )


def _finish(
    out: Path,
    header: dict[str, Any],
    log: _Log,
    loaded: LoadedGains,
    spec: RunSpec,
    *,
    status: str,
    exit_code: int,
    message: str,
    misses: int,
    real_time: bool,
    stop_written: bool,
) -> RunResult:
    """Write log.csv first (the record matters most), then metrics.json and compare.png.

    A step run that reached its end gets its verdict (:func:`step_verdict`) before the log
    is written, so the log header, metrics.json and the exit code all carry it.
    """
    timing = _timing(log, misses, real_time)
    samples = timing["samples"]
    if status == "completed" and spec.experiment == "step" and samples >= 2:
        rows = np.array([p != "stop" for p in log.phase], dtype=bool)
        theta, alpha = log.column("theta")[rows], log.column("alpha")[rows]
        try:
            verdict_status, verdict = step_verdict(
                log.column("t")[rows],
                theta + alpha,
                spec.theta_d,
                alpha=alpha,
                v_cmd=log.column("V_cmd")[rows],
                v_max=float(loaded.voltage_limit_V),
            )
        except ConfigError as exc:  # e.g. repeated time stamps: keep the record regardless
            verdict_status, verdict = status, f"no verdict ({exc})"
        message = (
            f"{message}; {verdict}"
            if verdict_status == "completed"
            else f"ran the full {spec.duration:g} s, but {verdict}"
        )
        status = verdict_status
        exit_code = EXIT_CODES[status]
    header = {
        **header,
        "status": {"status": status, "exit_code": exit_code, "message": message},
        "timing": timing,
    }
    with _signals_deferred([]):  # a second Ctrl-C must not cost the record
        files = {"log": str(atomic_write_text(out / "log.csv", _format_log(header, log)))}
    result = RunResult(
        status=status,
        exit_code=exit_code,
        message=message,
        samples=samples,
        stop_written=stop_written,
        timing=timing,
    )
    rlog = read_log(out / "log.csv")
    pred = predict(rlog, loaded)
    report: dict[str, Any] = {
        "experiment": spec.experiment,
        "status": status,
        "exit_code": exit_code,
        "message": message,
        "samples": samples,
        "timing": timing,
    }
    if spec.experiment == "step":
        measured = log_metrics(rlog)
        result.metrics = measured.to_dict() if measured is not None else None
        predicted = pred.metrics() if pred is not None else None
        result.predicted = predicted.to_dict() if predicted is not None else None
        report |= {
            "metrics": result.metrics,
            "predicted_sampled_loop": result.predicted,
            "prediction_model": pred.model if pred is not None else None,
            "settle_hold_s": DEFAULT_SETTLE_HOLD_S,
            "metrics_note": "exact metrics (tuner.sim.metrics.step_metrics) of the measured tip "
            "angle theta + alpha over the logged control samples; settled only if the tip "
            f"stays inside the 2 % band for {DEFAULT_SETTLE_HOLD_S:g} s before the record "
            "ends. The prediction is the sampled 3-mode loop model "
            "(tuner.sim.sampled_loop.simulate_sampled) with the gains file's nominal "
            "parameters, the run's rate and derivative filters",
        }
    else:
        report["metrics_note"] = (
            "pulse experiment: no step metrics; run `cltune identify` on log.csv"
        )
    files["metrics"] = str(atomic_write_json(out / "metrics.json", report))
    if rlog.n_control >= 2:
        from tuner.plots.common import save_figure

        files["compare"] = str(save_figure(plot_compare(rlog, pred), out / "compare.png"))
    result.files = files
    return result


# --------------------------------------------------------------------------- reading logs
@dataclass(frozen=True)
class RigLog:
    """A rig log read back (:func:`read_log`).

    Attributes
    ----------
    header : dict
        The ``#`` metadata (JSON values).
    data : dict of ndarray
        Numeric columns of :data:`LOG_COLUMNS` (all rows, the ``stop`` row included).
    phase : ndarray of str
        The phase column.
    path : Path
    """

    header: dict[str, Any]
    data: dict[str, np.ndarray]
    phase: np.ndarray
    path: Path

    @property
    def control(self) -> np.ndarray:
        """Boolean mask of the sampled rows (everything but the final ``stop`` row)."""
        return self.phase != "stop"

    @property
    def n_control(self) -> int:
        """Number of sampled rows."""
        return int(self.control.sum())

    def column(self, name: str, *, control_only: bool = True) -> np.ndarray:
        """A numeric column, by default without the ``stop`` row."""
        if name not in self.data:
            raise ConfigError(f"{self.path}: no column {name!r}; columns: {', '.join(self.data)}")
        col = self.data[name]
        return col[self.control] if control_only else col

    def segments(self, phase: str) -> list[tuple[int, int]]:
        """Index ranges [i0, i1) of the sampled rows that are in ``phase``, in time order."""
        mask = self.phase[self.control] == phase
        edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
        return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]

    @property
    def run(self) -> dict[str, Any]:
        """The ``run`` header (experiment, rate, limits)."""
        return self.header.get("run", {})


def read_log(path: str | Path) -> RigLog:
    """Read a ``log.csv`` written by :func:`run_rig`.

    Raises
    ------
    ConfigError
        The file is missing, unreadable, not a cltune rig log, lacks a column or holds a
        value that is not a number (the message names the line).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: log file not found") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text (a rig log is CSV)") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read log file ({exc.strerror})") from None
    lines = text.splitlines()
    if not lines or lines[0].strip() != f"# {LOG_FORMAT}":
        raise ConfigError(
            f"{path}: not a cltune rig log (expected a first line '# {LOG_FORMAT}'); "
            "logs come from `cltune rig`"
        )
    header: dict[str, Any] = {}
    body_start = len(lines)
    for i, line in enumerate(lines[1:], start=1):
        if not line.startswith("#"):
            body_start = i
            break
        key, sep, value = line[1:].partition(":")
        if not sep:
            continue
        try:
            header[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            raise ConfigError(f"{path}: line {i + 1}: metadata is not valid JSON") from None
    rows = list(csv.reader(lines[body_start:]))
    if not rows:
        raise ConfigError(f"{path}: no column header row after the metadata")
    names = rows[0]
    missing = [c for c in ("t", "theta", "alpha", "V_cmd", "V_applied", "phase") if c not in names]
    if missing:
        raise ConfigError(f"{path}: missing column(s) {', '.join(missing)}")
    idx = {n: j for j, n in enumerate(names)}
    numeric = [n for n in names if n != "phase"]
    data = {n: np.empty(len(rows) - 1) for n in numeric}
    phase = []
    for r, row in enumerate(rows[1:]):
        if len(row) != len(names):
            raise ConfigError(
                f"{path}: line {body_start + r + 2}: expected {len(names)} values, got {len(row)}"
            )
        for n in numeric:
            try:
                data[n][r] = float(row[idx[n]])
            except ValueError:
                raise ConfigError(
                    f"{path}: line {body_start + r + 2}: {n} = {row[idx[n]]!r} is not a number"
                ) from None
        phase.append(row[idx["phase"]])
    return RigLog(header=header, data=data, phase=np.array(phase, dtype=str), path=path)


def _law_from_header(rlog: RigLog) -> tuple[np.ndarray, float]:
    try:
        K = np.asarray(rlog.header["K"], dtype=float).reshape(4)
        v_max = float(rlog.header["voltage_limit_V"])
    except (KeyError, TypeError, ValueError):
        raise ConfigError(f"{rlog.path}: header lacks a valid K / voltage_limit_V") from None
    return K, v_max


def log_metrics(rlog: RigLog) -> StepMetrics | None:
    """Exact step metrics (``tuner.sim.metrics.step_metrics``) of a step log's measured tip angle.

    Returns None for a pulse log or one with fewer than 2 samples.
    """
    run = rlog.run
    if run.get("experiment", "step") != "step" or rlog.n_control < 2:
        return None
    _, v_max = _law_from_header(rlog)
    theta = rlog.column("theta")
    alpha = rlog.column("alpha")
    return step_metrics(
        rlog.column("t"),
        theta + alpha,
        math.radians(float(run["theta_d_deg"])),
        alpha=alpha,
        v_cmd=rlog.column("V_cmd"),
        v_max=v_max,
    )


@dataclass(frozen=True)
class Prediction:
    """A model's response for a logged experiment.

    Attributes
    ----------
    t : ndarray, (n,)
        Sample times [s].
    alpha, theta : ndarray, (n,)
        True tip deflection and hub angle [rad].
    v_cmd, v_applied : ndarray, (n,)
        Commanded (before the clamp) and applied voltage [V].
    theta_d : float or None
        Set-point [rad] (None for a pulse experiment).
    v_max : float
        Voltage limit [V].
    model : str
        What predicted it, for legends and reports (e.g. the :attr:`LoopModel.label
        <tuner.sim.sampled_loop.LoopModel.label>` of the sampled loop).
    short : str
        A short name of the model for legends, e.g. ``"sampled 3-mode loop"``.
    """

    t: np.ndarray
    alpha: np.ndarray
    theta: np.ndarray
    v_cmd: np.ndarray
    v_applied: np.ndarray
    theta_d: float | None
    v_max: float
    model: str = ""
    short: str = ""
    _metrics: StepMetrics | None = None

    @property
    def tip(self) -> np.ndarray:
        """Tip angle theta + alpha [rad]."""
        return self.theta + self.alpha

    def metrics(self) -> StepMetrics | None:
        """Step metrics of the prediction (None for a pulse experiment)."""
        return self._metrics


def predict(rlog: RigLog, loaded: LoadedGains | None = None) -> Prediction | None:
    """Model prediction of a logged experiment (nominal parameters of the header).

    ``step``: the sampled loop that runs (:func:`tuner.sim.sampled_loop.simulate_sampled`) of the
    logged law, alpha as the gauge reads it (what the log records), on the nominal
    scenario (:func:`tuner.sim.sampled_loop.nominal_scenario`: the gains file's parameters,
    1 % modal damping, calibrated gauge at the clamp) with
    :data:`PREDICTION_MODES` link modes, at the run's rate and with the run's derivative
    filters, over the planned duration. ``pulse``: the design model driven open loop by the
    logged V_applied (zero-order hold, exact). None when the log has fewer than 2 samples.
    """
    from plant.parameters import FlexibleLinkParams
    from tuner.sim.sampled_loop import LoopModel, discretise, nominal_scenario, simulate_sampled

    if rlog.n_control < 2:
        return None
    run = rlog.run
    if loaded is not None:
        params, K, v_max = loaded.params, loaded.K, loaded.voltage_limit_V
    else:
        params = FlexibleLinkParams.from_mapping(rlog.header.get("nominal_parameters", {}))
        K, v_max = _law_from_header(rlog)
    rate = float(run.get("rate_hz", 1000.0))
    if run.get("experiment", "step") == "step":
        theta_d = math.radians(float(run["theta_d_deg"]))
        loop = LoopModel(
            n_modes=PREDICTION_MODES,
            rate_hz=rate,
            filter_cutoff_hz=float(run.get("filter_cutoff_rad_s", 2.0 * math.pi * 50.0))
            / (2.0 * math.pi),
            filter_damping=float(run.get("filter_damping", 0.9)),
        )
        plants = discretise([nominal_scenario(params)], loop)
        rec = simulate_sampled(
            K, plants, theta_d=theta_d, duration=float(run["duration_s"]), v_max=v_max
        )
        # predict what the log will show: alpha as the calibrated gauge reads it (the log's
        # alpha and tip angle are the gauge's), not the true tip deflection
        row = step_metrics_batch(
            rec.t,
            rec.theta + rec.alpha_meas,
            theta_d,
            alpha=rec.alpha_meas,
            v_cmd=rec.v_cmd,
            v_max=v_max,
        )[0]
        return Prediction(
            t=rec.t,
            alpha=rec.alpha_meas[0],
            theta=rec.theta[0],
            v_cmd=rec.v_cmd[0],
            v_applied=np.clip(rec.v_cmd[0], -v_max, v_max),
            theta_d=theta_d,
            v_max=v_max,
            model=loop.label,
            short=f"sampled {loop.n_modes}-mode loop",
            _metrics=StepMetrics(**{k: float(v) for k, v in zip(METRIC_NAMES, row, strict=True)}),
        )
    t = rlog.column("t")
    v = rlog.column("V_applied")
    plant = HifiPlant.from_design(params)
    x = np.zeros((t.size, 4))
    for i in range(t.size - 1):
        x[i] = plant.outputs()
        plant.advance(t[i + 1] - t[i], v[i])
    x[-1] = plant.outputs()
    return Prediction(
        t=t,
        alpha=x[:, 0],
        theta=x[:, 1],
        v_cmd=v,
        v_applied=v,
        theta_d=None,
        v_max=v_max,
        model="design model (eqs. 28-33), open loop on the logged voltage",
        short="design model, same voltage",
    )


def plot_compare(rlog: RigLog, pred: Prediction | None) -> Any:
    """Measured vs predicted: tip (or hub) angle, tip deflection, voltage; limits drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tuner.plots.common import BAND

    run = rlog.run
    step = run.get("experiment", "step") == "step"
    t = rlog.column("t")
    theta, alpha = rlog.column("theta"), rlog.column("alpha")
    v_app, v_cmd = rlog.column("V_applied"), rlog.column("V_cmd")
    _, v_max = _law_from_header(rlog)
    t_end = max(float(run.get("duration_s", t[-1])), float(t[-1]))
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(9, 8.5), sharex=True)
    backend = rlog.header.get("rig", {}).get("backend", "?")
    meas = f"measured ({backend} rig)"
    if step:
        ref = float(run["theta_d_deg"])
        ax1.axhline(ref, color="k", lw=0.8, ls="--", label="set-point")
        ax1.axhspan(
            ref - BAND * abs(ref),
            ref + BAND * abs(ref),
            color="tab:green",
            alpha=0.15,
            label="2% band",
        )
        ax1.plot(t, np.degrees(theta + alpha), color="tab:orange", lw=1.2, label=f"tip, {meas}")
        if pred is not None:
            ax1.plot(
                pred.t,
                np.degrees(pred.tip),
                color="tab:blue",
                lw=1.0,
                ls="--",
                label=f"tip, {pred.short} prediction",
            )
        ax1.plot(t, np.degrees(theta), color="0.55", lw=0.8, label=f"hub θ, {meas}")
        hub_lim = float(run.get("theta_limit_deg", math.nan))
        peak_hub = float(np.max(np.abs(np.degrees(theta)))) if theta.size else 0.0
        if math.isfinite(hub_lim) and peak_hub > 0.8 * hub_lim:
            ax1.axhline(
                math.copysign(hub_lim, ref),
                color="tab:red",
                lw=0.8,
                ls=":",
                label=f"hub limit |θ| = {hub_lim:g} deg",
            )
        ax1.set_ylabel("angle [deg]")
        ax1.set_title("(a) tracking of the set-point: tip angle θ+α")
    else:
        ax1.plot(t, np.degrees(theta), color="tab:orange", lw=1.2, label=f"hub θ, {meas}")
        if pred is not None:
            ax1.plot(
                pred.t,
                np.degrees(pred.theta),
                color="tab:blue",
                lw=1.0,
                ls="--",
                label=f"hub θ, predicted ({pred.short})",
            )
        ax1.set_ylabel("hub angle θ [deg]")
        ax1.set_title("(a) hub response to the voltage doublets")
        for n, (i0, i1) in enumerate(rlog.segments("free")):
            for ax in (ax1, ax2, ax3):
                ax.axvspan(
                    t[i0],
                    t[i1 - 1],
                    color="0.92",
                    zorder=0,
                    label="free oscillation (0 V)" if (n == 0 and ax is ax1) else None,
                )
    ax2.plot(t, np.degrees(alpha), color="tab:orange", lw=1.0, label=meas)
    if pred is not None:
        ax2.plot(
            pred.t,
            np.degrees(pred.alpha),
            color="tab:blue",
            lw=1.0,
            ls="--",
            label=f"{pred.short} prediction" if step else f"predicted ({pred.short})",
        )
    lim = float(run.get("alpha_limit_deg", math.nan))
    if math.isfinite(lim):
        # Draw the limit only when the record comes near it; otherwise it would squash the
        # trace, so it is named in the title instead.
        peak = float(np.max(np.abs(np.degrees(alpha)))) if alpha.size else 0.0
        if peak > 0.4 * lim:
            for s in (1, -1):
                ax2.axhline(
                    s * lim,
                    color="tab:red",
                    lw=0.8,
                    ls=":",
                    label=f"±{lim:g} deg safety limit" if s == 1 else None,
                )
            ax2.set_title("(b) tip deflection")
        else:
            ax2.set_title(f"(b) tip deflection (safety limit ±{lim:g} deg, off scale)")
    else:
        ax2.set_title("(b) tip deflection")
    ax2.set_ylabel("tip deflection α [deg]")
    ax3.plot(t, v_cmd, color="0.6", lw=0.7, label="commanded (measured run)")
    ax3.plot(t, v_app, color="tab:orange", lw=1.1, label="applied (measured run)")
    if pred is not None and step:
        ax3.plot(
            pred.t,
            pred.v_applied,
            color="tab:blue",
            lw=1.0,
            ls="--",
            label=f"applied, {pred.short} prediction",
        )
    for s in (1, -1):
        ax3.axhline(
            s * v_max,
            color="tab:red",
            lw=1.0,
            ls=":",
            label=f"±{v_max:g} V limit" if s == 1 else None,
        )
    ax3.set_ylim(-1.3 * v_max, 1.3 * v_max)
    ax3.set_ylabel("voltage [V]")
    ax3.set_xlabel("time [s]")
    ax3.set_title("(c) control effort")
    status = rlog.header.get("status", {})
    if status.get("status") is not None and status.get("status") not in RAN_TO_END:
        t_stop = float(rlog.column("t", control_only=False)[-1])
        for ax in (ax1, ax2, ax3):
            ax.axvline(t_stop, color="tab:red", lw=1.2)
        ax1.text(
            t_stop,
            0.02,
            f" stopped ({status['status']}), 0 V",
            color="tab:red",
            transform=ax1.get_xaxis_transform(),
            fontsize=8,
        )
    for ax in (ax1, ax2, ax3):
        ax.grid(alpha=0.3)
        ax.set_xlim(0, t_end)
        ax.legend(fontsize=7, loc="best")
    g = rlog.header.get("gains", {})
    gains = ", ".join(f"{k} {v:g}" for k, v in g.items())
    what = gains if step else "open loop: the gains file sets only the voltage limit"
    ended = status.get("message", "")
    if len(ended) > 110:
        ended = ended[:107] + "..."
    fig.suptitle(
        f"{'step' if step else 'pulse'} experiment, {backend} rig: measured vs predicted\n"
        f"{what}\nrun {_status_words(status.get('status', '?'))}: {ended}",
        fontsize=10,
    )
    fig.tight_layout()
    return fig
