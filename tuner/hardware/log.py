"""The rig log: rows kept in memory during a run, ``log.csv`` written after it and read back.

``log.csv`` (format :data:`LOG_FORMAT`): a first line ``# cltune rig log, format 1``, then
``# key: <JSON>`` metadata lines (the rig, the run, the gains and K, the voltage limit, the
nominal parameters, the status and the loop timing), a header row of :data:`LOG_COLUMNS` and
one row per sample; the last row (phase ``stop``) is the final 0 V write.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import read_text
from plant.errors import ConfigError
from plant.rig import Rig
from tuner.control.gains_file import LoadedGains
from tuner.hardware.experiment import RunSpec

__all__ = [
    "LOG_COLUMNS",
    "LOG_FORMAT",
    "LogBuffer",
    "RigLog",
    "format_log",
    "law_from_header",
    "log_header",
    "read_log",
]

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

_REQUIRED = ("t", "theta", "alpha", "V_cmd", "V_applied", "phase")
"""Columns :func:`read_log` insists on."""

_COUNTS = LOG_COLUMNS.index("encoder_counts")


# --------------------------------------------------------------------------- during the run
class LogBuffer:
    """Rows kept in memory during the run (no file I/O in the real-time loop).

    Parameters
    ----------
    capacity : int
        Rows to allocate up front (the buffer doubles when full).
    """

    def __init__(self, capacity: int) -> None:
        self.num = np.full((capacity, len(LOG_COLUMNS) - 1), np.nan)
        self.phase: list[str] = []
        self.n = 0

    def add(self, row: tuple[float, ...], phase: str) -> None:
        """Append one row of the numeric columns of :data:`LOG_COLUMNS` and its phase."""
        if self.n == self.num.shape[0]:
            self.num = np.vstack([self.num, np.full_like(self.num, np.nan)])
        self.num[self.n] = row
        self.phase.append(phase)
        self.n += 1

    def add_stop(self, t: float, theta: float, alpha: float, written: bool) -> None:
        """Append the ``stop`` row: 0 V commanded, 0 V applied if ``written`` (else NaN)."""
        nan = math.nan
        self.add((t, theta, alpha, 0.0, 0.0 if written else nan, *[nan] * 5), "stop")

    def column(self, name: str) -> np.ndarray:
        """The rows so far of a numeric column."""
        return self.num[: self.n, LOG_COLUMNS.index(name)]

    def control_rows(self) -> np.ndarray:
        """Boolean mask of the sampled rows (all but the ``stop`` row)."""
        return np.array([p != "stop" for p in self.phase], dtype=bool)

    def timing(self, misses: int, real_time: bool) -> dict[str, Any]:
        """Loop time (read to write, wall clock) and period statistics of the control rows
        [ms], with the ``deadline_misses`` and the ``pacing`` (real or simulated time)."""
        ctrl = self.control_rows()
        lt = self.column("loop_time")[ctrl]
        t = self.column("t")[ctrl]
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
            out |= {
                "period_mean_ms": math.nan,
                "period_std_ms": math.nan,
                "period_max_ms": math.nan,
            }
        if "loop_time_mean_ms" not in out:
            out |= {"loop_time_mean_ms": None, "loop_time_max_ms": None, "loop_time_p99_ms": None}
        return out


def log_header(
    loaded: LoadedGains, spec: RunSpec, rig: Rig, extra: dict[str, Any] | None
) -> dict[str, Any]:
    """The ``#`` metadata of a run's log (``extra`` appended), before its status is known."""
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


def format_log(header: dict[str, Any], log: LogBuffer) -> str:
    """The text of ``log.csv``: the format line, the metadata, the column header, the rows."""
    buf = io.StringIO()
    buf.write(f"# {LOG_FORMAT}\n")
    for key, value in header.items():
        buf.write(f"# {key}: {json.dumps(_plain(value), allow_nan=True)}\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(LOG_COLUMNS)
    for i in range(log.n):
        row = log.num[i]
        cells = [repr(float(v)) if np.isfinite(v) else "nan" for v in row]
        cells[_COUNTS] = str(int(row[_COUNTS])) if np.isfinite(row[_COUNTS]) else "nan"
        w.writerow([*cells, log.phase[i]])
    return buf.getvalue()


def _plain(value: Any) -> Any:
    """``value`` with numpy scalars turned into Python ones (for JSON)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


# --------------------------------------------------------------------------- reading logs
@dataclass(frozen=True)
class RigLog:
    """A rig log read back by :func:`read_log`.

    Rows are in time order. :meth:`column` and :meth:`segments` leave out the final
    ``stop`` row (``column(name, control_only=False)`` keeps it).

    Attributes
    ----------
    header : dict
        The ``#`` metadata (JSON values).
    data : dict of ndarray
        Numeric columns of :data:`LOG_COLUMNS` (all rows, the ``stop`` row included).
    phase : ndarray of str
        The phase column.
    path : Path
        The file it was read from.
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
    """Read a ``log.csv`` written by :func:`tuner.hardware.runner.run_rig`.

    Raises
    ------
    ConfigError
        The file is missing, unreadable, not a cltune rig log, lacks a column or holds a
        value that is not a number (the message names the line).
    """
    path = Path(path)
    lines = read_text(path, "log file").splitlines()
    if not lines or lines[0].strip() != f"# {LOG_FORMAT}":
        raise ConfigError(
            f"{path}: not a cltune rig log (expected a first line '# {LOG_FORMAT}'); "
            "logs come from `cltune rig`"
        )
    header, body_start = _read_metadata(path, lines)
    rows = list(csv.reader(lines[body_start:]))
    if not rows:
        raise ConfigError(f"{path}: no column header row after the metadata")
    data, phase = _read_rows(path, rows, first_line=body_start + 1)
    return RigLog(header=header, data=data, phase=phase, path=path)


def _read_metadata(path: Path, lines: list[str]) -> tuple[dict[str, Any], int]:
    """The ``#`` metadata after the format line, and the index of the first other line."""
    header: dict[str, Any] = {}
    for i, line in enumerate(lines[1:], start=1):
        if not line.startswith("#"):
            return header, i
        key, sep, value = line[1:].partition(":")
        if not sep:
            continue
        try:
            header[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            raise ConfigError(f"{path}: line {i + 1}: metadata is not valid JSON") from None
    return header, len(lines)


def _read_rows(
    path: Path, rows: list[list[str]], first_line: int
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The numeric columns and the phase column of the CSV ``rows`` (the first is the column
    header, on line ``first_line`` of the file, counted from 1)."""
    names = rows[0]
    missing = [c for c in _REQUIRED if c not in names]
    if missing:
        raise ConfigError(f"{path}: missing column(s) {', '.join(missing)}")
    idx = {n: j for j, n in enumerate(names)}
    numeric = [n for n in names if n != "phase"]
    data = {n: np.empty(len(rows) - 1) for n in numeric}
    phase = []
    for r, row in enumerate(rows[1:]):
        line = first_line + r + 1
        if len(row) != len(names):
            raise ConfigError(f"{path}: line {line}: expected {len(names)} values, got {len(row)}")
        for n in numeric:
            try:
                data[n][r] = float(row[idx[n]])
            except ValueError:
                raise ConfigError(
                    f"{path}: line {line}: {n} = {row[idx[n]]!r} is not a number"
                ) from None
        phase.append(row[idx["phase"]])
    return data, np.array(phase, dtype=str)


def law_from_header(rlog: RigLog) -> tuple[np.ndarray, float]:
    """(K, voltage limit [V]) of the law recorded in a log's header.

    Raises
    ------
    ConfigError
        The header lacks a valid ``K`` or ``voltage_limit_V``.
    """
    try:
        K = np.asarray(rlog.header["K"], dtype=float).reshape(4)
        v_max = float(rlog.header["voltage_limit_V"])
    except (KeyError, TypeError, ValueError):
        raise ConfigError(f"{rlog.path}: header lacks a valid K / voltage_limit_V") from None
    return K, v_max
