"""What a rig run reports: its verdict (status), log.csv, metrics.json and compare.png.

A step run that reaches its end gets a verdict from its metrics (:func:`step_verdict`):
settled only if the tip stays inside the 2 % band for at least ``settle_hold_s`` (0.5 s)
before the record ends (:mod:`tuner.sim.metrics`); otherwise ``not settled``, or ``limit
cycle`` when the last second still oscillates with the voltage saturated more than 10 % of
it. Either is never reported as ``completed``.

Then (:func:`finish`) the streamed ``log.csv`` gets its footer (status, timing) and is
fsynced (:class:`tuner.hardware.log.LogStream`), the exact metrics of the record
(``tuner.sim.metrics.step_metrics``) go to ``metrics.json`` next to the prediction of the
sampled 3-mode loop model (:mod:`tuner.hardware.prediction`), and ``compare.png`` overlays
the two (:func:`plot_compare`). Should the out folder have become unwritable during the run,
all three go to a rescue folder (:func:`rescue_bases`, the temp dir last) that the message
names; :attr:`RunResult.record_elsewhere` is then set whatever the run's status (the run
ran; its record is not whole in the out folder).

The run's verdict is its :attr:`RunResult.status` (one of :data:`STATUSES`); ``cltune rig``
maps it to its exit code (``tuner.cli._common.RIG_EXIT``).
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import atomic_write_json, atomic_write_text
from plant.errors import ConfigError
from tuner.control.gains_file import LoadedGains
from tuner.hardware.experiment import (
    LIMIT_CYCLE_SATURATED_FRACTION,
    LIMIT_CYCLE_WINDOW_S,
    RunSpec,
)
from tuner.hardware.log import (
    LogBuffer,
    LogStream,
    RigLog,
    format_log,
    law_from_header,
    read_log,
)
from tuner.hardware.loop import LoopEnd
from tuner.hardware.prediction import PREDICTION_MODES, Prediction, predict
from tuner.sim.metrics import DEFAULT_SETTLE_HOLD_S, StepMetrics, step_metrics

__all__ = [
    "RAN_TO_END",
    "STATUSES",
    "RunResult",
    "finish",
    "log_metrics",
    "not_run_footer",
    "plot_compare",
    "rescue_bases",
    "status_words",
    "step_verdict",
]

STATUSES: tuple[str, ...] = (
    "completed",
    "not settled",
    "limit cycle",
    "limit",
    "deadline",
    "fault",
    "interrupted",
)
"""The statuses of a run that started: it ran to the end of its record (and, for a step,
settled; or did not settle; or ended in a limit cycle), a safety limit tripped, the
missed-deadline budget was exceeded, the rig failed, or a stop signal came."""

RAN_TO_END: frozenset[str] = frozenset({"completed", "not settled", "limit cycle"})
"""Statuses of a run that reached the end of its record (the others were stopped early)."""

_SUMMARY_METRICS = (
    ("settling_time_s", "settling time [s]"),
    ("overshoot_pct", "overshoot [%]"),
    ("peak_tip_deflection_deg", "peak |alpha| [deg]"),
    ("peak_command_V", "peak |V_cmd| [V]"),
    ("saturated_fraction", "time saturated [-]"),
)
"""The metrics the terminal summary lists: (key, label)."""


def status_words(status: str) -> str:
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
    message : str
        One line saying why the run ended.
    samples : int
        Control samples logged (the final ``stop`` row not counted).
    stop_written : bool
        True when the final 0 V write succeeded.
    timing : dict
        Loop-timing statistics (see :meth:`tuner.hardware.log.LogBuffer.timing`).
    metrics : dict or None
        Exact metrics of the logged step (``step`` experiments with >= 2 samples).
    predicted : dict or None
        The sampled 3-mode loop model's metrics for the same experiment.
    files : dict
        Paths written.
    rescued_to : str or None
        The rescue folder, when the out folder could not take the record.
    record_elsewhere : bool
        The out folder could not take the record: it is in ``rescued_to`` or, when that is
        None, only the rows streamed before the failure are on disk.
    """

    status: str
    message: str
    samples: int
    stop_written: bool
    timing: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] | None = None
    predicted: dict[str, Any] | None = None
    files: dict[str, str] = field(default_factory=dict)
    rescued_to: str | None = None
    record_elsewhere: bool = False

    def summary(self, exit_code: int | None = None) -> str:
        """A few lines for the terminal (``exit_code``: the command's, shown when given)."""
        code = "" if exit_code is None else f" (exit {exit_code})"
        lines = [f"run {status_words(self.status)}{code}: {self.message}"]
        tm = self.timing
        if tm.get("loop_time_mean_ms") is not None:
            lines.append(
                f"loop timing ({tm['pacing']}): mean {tm['loop_time_mean_ms']:.3f} ms, "
                f"max {tm['loop_time_max_ms']:.3f} ms, p99 {tm['loop_time_p99_ms']:.3f} ms; "
                f"period mean {tm['period_mean_ms']:.4f} ms, max {tm['period_max_ms']:.4f} ms; "
                f"{tm['deadline_misses']} missed deadline(s)"
            )
        if self.metrics:
            lines += self._metric_lines()
        return "\n".join(lines)

    def _metric_lines(self) -> list[str]:
        """The measured and predicted metrics, one line each (after a heading)."""
        m, p = self.metrics or {}, self.predicted or {}
        lines = []
        if self.status not in RAN_TO_END:
            lines.append(
                "(measured metrics cover only the record up to the stop; the prediction "
                "is the full experiment)"
            )
        lines.append(
            f"metric                      measured    predicted (sampled "
            f"{PREDICTION_MODES}-mode loop)"
        )
        for key, label in _SUMMARY_METRICS:
            lines.append(f"{label:<26}  {m[key]:>9.4g}    {p.get(key, math.nan):>9.4g}")
        return lines


# --------------------------------------------------------------------------- the verdict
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
    v_max: float,
    v_cmd: np.ndarray,
    alpha: np.ndarray,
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
    t, tip, theta_d, v_max, v_cmd, alpha, band, settle_hold_s
        The record, as :func:`tuner.sim.metrics.step_metrics` takes it: times [s] (m >= 2),
        measured tip angle theta + alpha [rad], non-zero set-point [rad], voltage limit [V],
        commanded voltage before the clamp [V], tip deflection [rad], settling band as a
        fraction of |theta_d| [-] (default 0.02), least time inside the band before the
        end [s] (default 0.5).

    Returns
    -------
    status : str
        ``completed``, ``not settled`` or ``limit cycle`` (of :data:`STATUSES`).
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
    return _unsettled_verdict(
        t,
        tip - theta_d,
        v_cmd,
        v_max,
        tol=band * abs(theta_d),
        band_pct=band_pct,
        settle_hold_s=settle_hold_s,
    )


def _unsettled_verdict(
    t: np.ndarray,
    err: np.ndarray,
    v_cmd: np.ndarray,
    v_max: float,
    *,
    tol: float,
    band_pct: str,
    settle_hold_s: float,
) -> tuple[str, str]:
    """``limit cycle`` or ``not settled`` for a record that did not settle, with the reason.

    ``err`` is the tip error tip - theta_d [rad], ``tol`` the half-width of the band [rad],
    ``band_pct`` the band as the reason names it.
    """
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


def log_metrics(rlog: RigLog) -> StepMetrics | None:
    """Exact step metrics (``tuner.sim.metrics.step_metrics``) of a step log's measured tip angle.

    Returns None for a pulse log or one with fewer than 2 samples.
    """
    run = rlog.run
    if run.get("experiment", "step") != "step" or rlog.n_control < 2:
        return None
    _, v_max = law_from_header(rlog)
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


# --------------------------------------------------------------------------- the files
def not_run_footer() -> dict[str, Any]:
    """The footer of a log whose rig never ran (it could not be opened)."""
    return {"status": {"status": "not run", "message": "rig not opened"}}


def rescue_bases() -> list[Path]:
    """Where a record the out folder could not take goes, in order: ``$CLTUNE_RESCUE_DIR``,
    ``$XDG_STATE_HOME/cltune/rescue`` (or ``~/.local/state/cltune/rescue``), then
    ``<temp>/cltune-rescue``."""
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    bases = [os.environ.get("CLTUNE_RESCUE_DIR"), str(Path(state) / "cltune" / "rescue")]
    bases.append(str(Path(tempfile.gettempdir()) / "cltune-rescue"))
    return [Path(b) for b in bases if b]


def _rescue_folders() -> list[Path]:
    name = f"rig-{datetime.now():%Y%m%d-%H%M%S}-{os.getpid()}"
    return [base / name for base in rescue_bases()]


def finish(
    out: Path,
    header: dict[str, Any],
    log: LogBuffer,
    stream: LogStream,
    loaded: LoadedGains,
    spec: RunSpec,
    end: LoopEnd,
    *,
    real_time: bool,
) -> RunResult:
    """Close the streamed log.csv with its footer, then write metrics.json and compare.png.

    A step run that reached its end gets its verdict (:func:`step_verdict`) before the
    footer is written, so the log, metrics.json and the result all carry it. When the
    stream lost rows (a full queue) the whole log is rewritten from memory; when the out
    folder cannot take a file, every file goes to a rescue folder (:func:`rescue_bases`)
    instead and :attr:`RunResult.record_elsewhere` is set.

    Parameters
    ----------
    out : Path
        The run's folder (exists).
    header : dict
        The log's metadata (:func:`tuner.hardware.log.log_header`).
    log : LogBuffer
        The rows of the run, the ``stop`` row last.
    stream : LogStream
        The log being streamed to ``out / "log.csv"``.
    loaded : LoadedGains
        The gains file of the run.
    spec : RunSpec
        The experiment.
    end : LoopEnd
        How the loop ended.
    real_time : bool
        Whether the rig was paced by the wall clock (for the timing report).
    """
    timing = log.timing(end.misses, real_time)
    status, message = end.status, end.message
    if status == "completed" and spec.experiment == "step" and timing["samples"] >= 2:
        status, message = _judge_step(log, loaded, spec, message)
    result = RunResult(
        status=status,
        message=message,
        samples=timing["samples"],
        stop_written=end.stop_written,
        timing=timing,
    )
    footer = {
        "status": {"status": status, "message": message},
        "timing": timing,
    }
    if end.rig is not None:  # as sampling started: the clock and the watchdog it armed
        footer["rig"] = end.rig
    stream.close(footer)
    try:
        if stream.error is None and stream.dropped:  # the file lacks rows: write it whole
            footer["stream_rewritten"] = f"{stream.dropped} row(s) dropped from the stream"
            atomic_write_text(stream.path, format_log(header, log, footer))
        elif stream.error is not None:
            raise OSError(stream.error)
        result.files = _write_reports(out, stream.path, spec, result, loaded)
    except OSError as exc:
        _rescue(result, out, header, log, footer, spec, loaded, exc)
    return result


def _write_reports(
    out: Path, log_path: Path, spec: RunSpec, result: RunResult, loaded: LoadedGains
) -> dict[str, str]:
    """metrics.json and compare.png of the log at ``log_path`` into ``out``; the files."""
    files = {"log": str(log_path)}
    try:
        rlog = read_log(log_path)
    except ConfigError as exc:  # the folder lost the file (moved, replaced, unreadable)
        raise OSError(f"cannot read back {log_path}: {exc}") from None
    pred = predict(rlog, loaded)
    files["metrics"] = str(
        atomic_write_json(out / "metrics.json", _report(spec, result, rlog, pred))
    )
    if rlog.n_control >= 2:
        from tuner.plots.common import save_figure

        files["compare"] = str(save_figure(plot_compare(rlog, pred), out / "compare.png"))
    return files


def _rescue(
    result: RunResult,
    out: Path,
    header: dict[str, Any],
    log: LogBuffer,
    footer: dict[str, Any],
    spec: RunSpec,
    loaded: LoadedGains,
    exc: OSError,
) -> None:
    """Write the whole record, from memory, into the first of the rescue folders
    (:func:`rescue_bases`, the temp dir last) that takes it, and say so in ``result``:
    ``record_elsewhere`` in any case, the run is never reported as if nothing
    ran. When no folder takes even the log, the message says so and where the rows
    streamed before the failure are."""
    reason = exc.strerror or str(exc)
    footer["rescued"] = {"out": str(out), "reason": reason}
    result.record_elsewhere = True
    base_message = result.message + f"; the out folder {out} could not take the record ({reason})"
    failures: list[str] = []
    for folder in _rescue_folders():
        result.message = f"{base_message}: the log, metrics and figure are in {folder}"
        footer["status"] = {"status": result.status, "message": result.message}
        try:
            folder.mkdir(parents=True, exist_ok=True)
            log_path = atomic_write_text(folder / "log.csv", format_log(header, log, footer))
        except OSError as err:
            failures.append(f"{folder}: {err.strerror or err}")
            with contextlib.suppress(OSError):
                folder.rmdir()  # leave no empty rescue folder
            continue
        result.rescued_to = str(folder)
        try:
            result.files = _write_reports(folder, log_path, spec, result, loaded)
        except OSError as err:  # the log is safe; say what is missing
            result.files = {"log": str(log_path)}
            result.message = (
                f"{base_message}: the log is in {folder} (metrics.json and compare.png could "
                f"not be written there: {err.strerror or err})"
            )
        return
    result.message = (
        f"{base_message}, nor could any rescue folder ({'; '.join(failures)}): the record is "
        f"LOST except the rows streamed to {out / 'log.csv'} before the failure"
    )


def _judge_step(
    log: LogBuffer, loaded: LoadedGains, spec: RunSpec, message: str
) -> tuple[str, str]:
    """(status, message) of a step run that ran to its end, by :func:`step_verdict`."""
    rows = log.control_rows()
    theta, alpha = log.column("theta")[rows], log.column("alpha")[rows]
    try:
        status, verdict = step_verdict(
            log.column("t")[rows],
            theta + alpha,
            spec.theta_d,
            alpha=alpha,
            v_cmd=log.column("V_cmd")[rows],
            v_max=float(loaded.voltage_limit_V),
        )
    except ConfigError as exc:  # e.g. repeated time stamps: keep the record regardless
        return "completed", f"{message}; no verdict ({exc})"
    if status == "completed":
        return status, f"{message}; {verdict}"
    return status, f"ran the full {spec.duration:g} s, but {verdict}"


def _report(
    spec: RunSpec, result: RunResult, rlog: RigLog, pred: Prediction | None
) -> dict[str, Any]:
    """The document of metrics.json (for a step, also sets ``result``'s metrics)."""
    report: dict[str, Any] = {
        "experiment": spec.experiment,
        "status": result.status,
        "record_elsewhere": result.record_elsewhere,
        "message": result.message,
        "samples": result.samples,
        "timing": result.timing,
    }
    if spec.experiment != "step":
        report["metrics_note"] = (
            "pulse experiment: no step metrics; run `cltune identify` on log.csv"
        )
        return report
    measured = log_metrics(rlog)
    result.metrics = measured.to_dict() if measured is not None else None
    predicted = pred.metrics() if pred is not None else None
    result.predicted = predicted.to_dict() if predicted is not None else None
    return report | {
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


def plot_compare(rlog: RigLog, pred: Prediction | None) -> Any:
    """Measured vs predicted figure of a log: tip (or hub) angle, tip deflection, voltage,
    limits drawn (:func:`tuner.plots.hardware.plot_rig_compare`); a matplotlib Figure."""
    from tuner.plots.hardware import plot_rig_compare

    _, v_max = law_from_header(rlog)
    status = rlog.header.get("status", {})
    stopped = status.get("status") is not None and status.get("status") not in RAN_TO_END
    return plot_rig_compare(
        rlog,
        pred,
        v_max=v_max,
        outcome=status_words(status.get("status", "?")),
        message=status.get("message", ""),
        stopped_as=status["status"] if stopped else None,
    )
