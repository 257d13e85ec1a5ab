"""Drive any :class:`plant.rig.Rig` at a fixed rate with a tuned law, safely, and log it.

:func:`run_rig` is one experiment from start to end: it refuses bad input before the rig is
opened (``ConfigError``, exit 2 from the CLI), runs the paced loop with the one sampled law
(:mod:`tuner.hardware.loop`, :class:`tuner.control.sampled_law.SampledController`), and
writes the log, the metrics and the figure with the run's verdict
(:mod:`tuner.hardware.report`).

The pieces:

- :mod:`tuner.hardware.experiment`: :class:`RunSpec`, the experiment and its limits;
- :mod:`tuner.hardware.loop`: the paced loop and its safe stop (0 V on every exit path);
- :mod:`tuner.hardware.log`: ``log.csv``, written and read back
  (:func:`~tuner.hardware.log.read_log`);
- :mod:`tuner.hardware.prediction`: the model's prediction of a logged run
  (:func:`~tuner.hardware.prediction.predict`);
- :mod:`tuner.hardware.report`: the verdict (:func:`~tuner.hardware.report.step_verdict`),
  the statuses (:data:`~tuner.hardware.report.STATUSES`), :class:`RunResult`,
  ``metrics.json`` and ``compare.png``.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any

from plant._io import check_target
from plant.errors import ConfigError
from plant.resources import require_memory
from plant.rig import Rig
from tuner.control.gains_file import LoadedGains
from tuner.hardware.experiment import EXPERIMENTS, RUN_BYTES_PER_SAMPLE, RunSpec
from tuner.hardware.log import LogBuffer, LogStream, log_header
from tuner.hardware.loop import LoopEnd, Progress, run_paced, stop_signals
from tuner.hardware.realtime import raise_priority, restore_priority
from tuner.hardware.report import RunResult, finish, not_run_footer

__all__ = [
    "EXPERIMENTS",
    "RIG_FILES",
    "RunResult",
    "RunSpec",
    "check_rig_folder",
    "run_rig",
]
"""run_rig and what a caller needs to call it (the CLI takes the experiment names and the
limit-cycle window from here); the rest is imported from the modules that define it."""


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
        Folder for ``log.csv`` (streamed during the run), ``metrics.json`` and
        ``compare.png`` (created). Should it become unwritable during the run, the record
        goes to a rescue folder (:func:`tuner.hardware.report.rescue_bases`) and the result
        says where (``RunResult.record_elsewhere``).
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
        The voltage limit of ``loaded`` is below the pulse amplitude or above the rig's
        amplifier limit, or ``out`` cannot be created or written (nothing has touched the
        rig then).
    RigError
        The rig could not be opened (nothing has run; no files are left).
    """
    out, created = _prepare(rig, loaded, spec, out)
    real_time = bool(getattr(rig, "real_time", True))
    received: list[str] = []
    with stop_signals(received):  # from here to the last file: signals only stop the loop
        priority = raise_priority() if real_time else {"requested": False}
        try:
            end, header, log, stream = _run(
                rig, loaded, spec, out, progress, header_extra, priority, received
            )
        except BaseException:
            if created:  # leave no empty output folder behind
                with contextlib.suppress(OSError):
                    out.rmdir()
            raise
        finally:
            restore_priority(priority)
        return finish(out, header, log, stream, loaded, spec, end, real_time=real_time)


def _prepare(rig: Rig, loaded: LoadedGains, spec: RunSpec, out: str | Path) -> tuple[Path, bool]:
    """The checks of :func:`run_rig` before the rig is touched, then the folder ``out``
    made; (the folder, True if it was created: removed again should the run not start)."""
    if not isinstance(spec, RunSpec):
        raise ConfigError(f"spec: expected a RunSpec, got {type(spec).__name__}")
    _check_voltage_limit(rig, loaded, spec)
    require_memory(
        "duration",
        spec.n_samples * RUN_BYTES_PER_SAMPLE,
        f"a run of {spec.n_samples} samples ({spec.duration:g} s at {spec.rate_hz:g} Hz)",
    )
    out = Path(out)
    check_rig_folder(out)
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"out: cannot create folder {out} ({exc.strerror})") from None
    return out, created


def _run(
    rig: Rig,
    loaded: LoadedGains,
    spec: RunSpec,
    out: Path,
    progress: Progress,
    header_extra: dict[str, Any] | None,
    priority: dict[str, Any],
    received: list[str],
) -> tuple[LoopEnd, dict[str, Any], LogBuffer, LogStream]:
    """Start the log stream, open the rig and run the loop; (how it ended, the log header,
    the rows in memory, the stream). Nothing is left on disk when the rig cannot be opened."""
    scheduling = {k: v for k, v in priority.items() if not k.startswith("previous")}
    header = log_header(loaded, spec, rig, {"scheduling": scheduling, **(header_extra or {})})
    try:
        stream = LogStream(out / "log.csv", header)
    except OSError as exc:
        raise ConfigError(
            f"out: cannot write {out / 'log.csv'} ({exc.strerror}); nothing ran"
        ) from None
    try:
        rig.open()
    except BaseException:
        stream.close(not_run_footer())
        with contextlib.suppress(OSError):
            (out / "log.csv").unlink()
        raise
    log = LogBuffer(spec.n_samples + 1)
    end = run_paced(
        rig,
        spec.controller(loaded.K, loaded.voltage_limit_V),
        spec,
        log,
        progress=progress,
        stream=stream,
        received=received,
    )
    return end, header, log, stream


RIG_FILES = ("log.csv", "metrics.json", "compare.png")
"""The files a rig run writes into its folder; ``log.csv`` marks the folder as a rig's."""
FOREIGN_FILES = ("gains.json", "gains.new.json", "report.md", "failed-report.md")
"""Files of another command's folder (a tune's or a simulate's): the rig does not write
beside them (its metrics.json would replace theirs)."""


def check_rig_folder(out: Path) -> None:
    """Refuse, before the rig is opened, an ``out`` the run cannot write into: one of
    :data:`RIG_FILES` that is a link or not a regular file
    (:func:`plant._io.check_target`), or another command's folder: one holding
    :data:`FOREIGN_FILES`, or a metrics.json without a log.csv beside it."""
    if out.is_dir():
        foreign = [n for n in FOREIGN_FILES if os.path.lexists(out / n)]
        if os.path.lexists(out / "metrics.json") and not os.path.lexists(out / "log.csv"):
            foreign.append("metrics.json")
        if foreign:
            raise ConfigError(
                f"out: {out} is another command's folder (it holds {foreign[0]}); the rig "
                "writes log.csv, metrics.json and compare.png: choose another folder"
            )
    for name in RIG_FILES:
        check_target(out / name, "out")


def _check_voltage_limit(rig: Rig, loaded: LoadedGains, spec: RunSpec) -> None:
    """Check the gains file's voltage limit against the pulse amplitude and against what the
    rig's amplifier can put out."""
    v_max = float(loaded.voltage_limit_V)
    if spec.experiment == "pulse" and spec.pulse_V > v_max:
        raise ConfigError(
            f"pulse_V: must not exceed the gains file's voltage_limit_V {v_max:g} V, "
            f"got {spec.pulse_V:g} V"
        )
    amp = float(getattr(rig, "amplifier_limit_V", float("inf")))
    if v_max > amp:
        raise ConfigError(
            f"voltage_limit_V: the gains file's {v_max:g} V exceeds what the rig's amplifier "
            f"can put out, {amp:g} V: the law would saturate where the file says it does not; "
            "use gains tuned for this limit"
        )
