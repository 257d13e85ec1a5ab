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
  the exit codes (:data:`~tuner.hardware.report.EXIT_CODES`), :class:`RunResult`,
  ``metrics.json`` and ``compare.png``.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

from plant.errors import ConfigError
from plant.rig import Rig
from tuner.control.gains_file import LoadedGains
from tuner.control.sampled_law import SampledController
from tuner.hardware.experiment import EXPERIMENTS, RunSpec
from tuner.hardware.log import LogBuffer, log_header
from tuner.hardware.loop import Progress, run_paced
from tuner.hardware.report import LIMIT_CYCLE_WINDOW_S, RunResult, finish

__all__ = ["EXPERIMENTS", "LIMIT_CYCLE_WINDOW_S", "RunResult", "RunSpec", "run_rig"]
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
    header = log_header(loaded, spec, rig, header_extra)
    log = LogBuffer(spec.n_samples + 1)
    ctrl = SampledController(
        loaded.K,
        theta_d=spec.theta_d,
        v_max=v_max,
        dt=spec.period,
        cutoff=spec.filter_cutoff,
        damping=spec.filter_damping,
    )
    real_time = bool(getattr(rig, "real_time", True))

    def remove_new_folder() -> None:  # leave no empty output folder behind
        if created:
            with contextlib.suppress(OSError):
                out.rmdir()

    end = run_paced(rig, ctrl, spec, log, progress=progress, on_open_failure=remove_new_folder)
    return finish(out, header, log, loaded, spec, end, real_time=real_time)
