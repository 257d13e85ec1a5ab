"""The rig log: streamed to ``log.csv`` while the run goes, kept in memory for the report,
and read back.

``log.csv`` (format :data:`LOG_FORMAT`): a first line ``# cltune rig log, format 2``, then
``# key: <JSON>`` metadata lines (the rig, the run, the gains and K, the voltage limit, the
nominal parameters, the loop's scheduling), a header row of :data:`LOG_COLUMNS`, one row per
sample - the last one (phase ``stop``) is the final 0 V write - and, once the run has ended,
``# key: <JSON>`` footer lines (the status, the loop timing, the stream's own record).

:class:`LogStream` writes it during the run: the metadata at the start, then rows handed to
a writer thread through a bounded queue (the control loop never waits for the disk; a row
that finds the queue full is counted as dropped), appended and flushed every
:data:`FLUSH_S` at the latest; the footer, a flush and an ``fsync`` at the end. A process
that is killed leaves every row up to its last flush. :func:`read_log` reads such a file and
says so (:attr:`RigLog.truncated`); format 1 (the whole file written after the run, the
status in the metadata) is still read.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import queue
import sys
import threading
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from plant._io import read_text
from plant.errors import ConfigError
from plant.rig import Rig
from plant.validation import is_real, shown
from tuner.control.gains_file import LoadedGains
from tuner.hardware.experiment import MAX_LOG_BYTES, RunSpec

__all__ = [
    "FLUSH_S",
    "LOG_COLUMNS",
    "LOG_FORMAT",
    "LogBuffer",
    "LogStream",
    "RigLog",
    "describe_rig",
    "format_log",
    "law_from_header",
    "log_header",
    "read_log",
]

LOG_FORMAT = "cltune rig log, format 2"
_READABLE_FORMATS = ("cltune rig log, format 1", LOG_FORMAT)
FLUSH_S = 0.05
"""The writer thread appends and flushes the rows it has at least this often [s]."""
QUEUE_ROWS = 20000
"""Rows the writer's queue holds (20 s at 1 kHz) before rows are dropped from the stream."""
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
    "missed_ticks",
    "phase",
)
"""Log columns: t [s since the first sample], theta, alpha [rad], V_cmd [V], V_applied [V,
what the rig reports it applied], loop_time [s, read to write on the wall clock], velocity
estimates [rad/s], raw encoder counts, raw gauge volts, the ticks missed just before this
sample (a late iteration: overruns of a hardware-timed board, skipped ticks of software
pacing) and the phase (control | rest | pulse | free | stop)."""

_REQUIRED = ("t", "theta", "alpha", "V_cmd", "V_applied", "phase")
"""Columns :func:`read_log` insists on."""

_COUNTS = LOG_COLUMNS.index("encoder_counts")
_WHOLE = (_COUNTS, LOG_COLUMNS.index("missed_ticks"))
"""Columns written as integers."""

MAX_GAP_S = 1.0
"""A log whose time stamps jump by more than this (and 1000 periods) is not one run [s]."""


# --------------------------------------------------------------------------- during the run
class LogBuffer:
    """Rows kept in memory during the run (no file I/O in the real-time loop).

    Parameters
    ----------
    capacity : int
        Rows to allocate up front (the buffer doubles when full).
    """

    def __init__(self, capacity: int) -> None:
        self.num = np.full((max(1, min(capacity, 1 << 16)), len(LOG_COLUMNS) - 1), np.nan)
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
        self.add((t, theta, alpha, 0.0, 0.0 if written else nan, *[nan] * 5, 0), "stop")

    def row_text(self, i: int) -> str:
        """Row ``i`` as a line of ``log.csv``."""
        return format_row(self.num[i], self.phase[i])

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
    rig_info = describe_rig(rig)
    return {
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "pid": os.getpid(),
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


def describe_rig(rig: Rig) -> dict[str, Any]:
    """``rig.describe()`` for a log, or what went wrong (a description is not worth failing
    a run for)."""
    try:
        return rig.describe()
    except Exception as exc:
        return {"describe_failed": " ".join(f"{type(exc).__name__}: {exc}".split())}


def format_row(row: Any, phase: str) -> str:
    """One sample as a line of ``log.csv`` (the numeric columns, then the phase): shortest
    round-trip reprs (``nan``, ``inf`` as such), integers for the counts (6 us a row)."""
    cells = [repr(float(v)) for v in row]
    for j in _WHOLE:
        if math.isfinite(row[j]):
            cells[j] = str(int(row[j]))
    return ",".join(cells) + f",{phase}\n"


def _metadata_lines(meta: dict[str, Any]) -> str:
    return "".join(f"# {k}: {json.dumps(_plain(v), allow_nan=True)}\n" for k, v in meta.items())


def _preamble(header: dict[str, Any]) -> str:
    """The format line, the metadata and the column header row."""
    return f"# {LOG_FORMAT}\n" + _metadata_lines(header) + ",".join(LOG_COLUMNS) + "\n"


def format_log(header: dict[str, Any], log: LogBuffer, footer: dict[str, Any]) -> str:
    """The whole text of ``log.csv`` from memory: the preamble, the rows, the footer."""
    buf = io.StringIO()
    buf.write(_preamble(header))
    for i in range(log.n):
        buf.write(log.row_text(i))
    buf.write(_metadata_lines(footer))
    return buf.getvalue()


class LogStream:
    """``log.csv`` written while the run goes (see the module docstring).

    Opening writes the metadata (and fsyncs it); :meth:`put` hands a row to the writer
    thread without blocking; :meth:`close` writes the rest and the footer, flushes and
    fsyncs. A write error does not stop the run: the stream records it
    (:attr:`error`) and stops writing, and the caller writes the record elsewhere.

    Parameters
    ----------
    path : Path
        The file (created or replaced).
    header : dict
        The metadata (:func:`log_header`).
    flush_s : float
        Longest time between two flushes [s] (default :data:`FLUSH_S`).

    Raises
    ------
    OSError
        The file cannot be created or its metadata not written.
    """

    def __init__(self, path: Path, header: dict[str, Any], *, flush_s: float = FLUSH_S) -> None:
        self.path = Path(path)
        self.flush_s = float(flush_s)
        self.rows_written = 0
        self.dropped = 0
        self.flushes = 0
        self.error: str | None = None
        self._queue: queue.Queue[str | None] = queue.Queue(maxsize=QUEUE_ROWS)
        self._file: TextIO = open(self.path, "w", encoding="utf-8", newline="")
        try:
            self._file.write(_preamble(header))
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError:
            self._file.close()
            raise
        self._thread = threading.Thread(target=self._write_rows, name="log-writer", daemon=True)
        self._thread.start()

    def put(self, line: str) -> None:
        """Queue one row (a line of :func:`format_row`); a full queue drops it (counted)."""
        try:
            self._queue.put_nowait(line)
        except queue.Full:
            self.dropped += 1

    def _write_rows(self) -> None:
        """The writer thread: take rows, append and flush them at least every flush_s."""
        _drop_real_time_priority()
        done = False
        while not done:
            lines: list[str] = []
            try:
                lines.append(self._queue.get(timeout=self.flush_s))
                while True:
                    lines.append(self._queue.get_nowait())
            except queue.Empty:
                pass
            if lines and lines[-1] is None:
                done = True
                lines.pop()
            if lines and self.error is None:
                try:
                    self._file.write("".join(lines))  # type: ignore[arg-type]
                    self._file.flush()
                    self.rows_written += len(lines)
                    self.flushes += 1
                except OSError as exc:
                    self.error = f"writing {self.path}: {exc.strerror or exc}"

    def close(self, footer: dict[str, Any]) -> None:
        """Write the queued rows and ``footer``, flush, fsync and close; ``footer`` gains the
        stream's own counts (key ``stream``). Never raises: a failure is in :attr:`error`."""
        self._queue.put(None)
        self._thread.join()
        footer["stream"] = {
            "rows_streamed": self.rows_written,
            "rows_dropped": self.dropped,
            "flushes": self.flushes,
            "flush_interval_s": self.flush_s,
        }
        try:
            if self.error is None:
                self._file.write(_metadata_lines(footer))
                self._file.flush()
                os.fsync(self._file.fileno())
        except OSError as exc:
            self.error = f"writing {self.path}: {exc.strerror or exc}"
        finally:
            try:
                self._file.close()
            except OSError as exc:  # pragma: no cover - a failing close after a good flush
                self.error = self.error or f"closing {self.path}: {exc.strerror or exc}"

    @property
    def complete(self) -> bool:
        """True when every row and the footer reached the file."""
        return self.error is None and self.dropped == 0


def _drop_real_time_priority() -> None:
    """The writer thread runs at normal priority even if the loop's thread raised its own
    (a thread created after ``sched_setscheduler`` inherits it)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux, or not permitted
        pass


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
        The ``#`` metadata (JSON values), the footer's included.
    data : dict of ndarray
        Numeric columns of :data:`LOG_COLUMNS` (all rows, the ``stop`` row included).
    phase : ndarray of str
        The phase column.
    path : Path
        The file it was read from.
    truncated : bool
        The file ends without the run's status (the process was killed or crashed while
        the log was being streamed): it holds the rows up to the last flush.
    """

    header: dict[str, Any]
    data: dict[str, np.ndarray]
    phase: np.ndarray
    path: Path
    truncated: bool = False

    @property
    def truncation_note(self) -> str:
        """One line about a truncated log ('' for a complete one)."""
        if not self.truncated:
            return ""
        t = self.data["t"]
        end = f"after t = {t[-1]:.3f} s" if t.size else "before the first sample"
        return (
            f"{self.path}: truncated log: it ends {end} without the run's status (the run "
            f"was killed or crashed); {t.size} row(s) up to the last flush are used"
        )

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
        The file is missing, unreadable, not a cltune rig log, lacks a column, holds a
        value that is not a number, or time stamps that are not those of one run at the
        header's rate (the message names the line).

    Notes
    -----
    A log streamed by a run that was killed ends without its footer, perhaps in the middle
    of a row: that row is dropped and the log is returned with ``truncated`` set.
    """
    path = Path(path)
    text = read_text(path, "log file", max_bytes=MAX_LOG_BYTES)
    lines = text.splitlines()
    cut = bool(lines) and not text.endswith(("\n", "\r"))
    if not lines or lines[0].strip() not in {f"# {f}" for f in _READABLE_FORMATS}:
        raise ConfigError(
            f"{path}: not a cltune rig log (expected a first line '# {LOG_FORMAT}'); "
            "logs come from `cltune rig`"
        )
    if cut:
        lines.pop()  # the last row was being written when the run died
    header, body_start = _read_metadata(path, lines, 1)
    body_end = next(
        (i for i in range(body_start, len(lines)) if lines[i].startswith("#")), len(lines)
    )
    footer, rest = _read_metadata(path, lines, body_end)
    if rest < len(lines):
        raise ConfigError(f"{path}: line {rest + 1}: a row after the footer metadata")
    rows = list(csv.reader(lines[body_start:body_end]))
    if not rows:
        raise ConfigError(f"{path}: no column header row after the metadata")
    data, phase = _read_rows(path, rows, first_line=body_start + 1)
    header |= footer
    _check_times(path, data["t"], phase, header.get("run"), first_line=body_start + 2)
    _check_values(path, data, phase, first_line=body_start + 2)
    truncated = cut or "status" not in header
    return RigLog(header=header, data=data, phase=phase, path=path, truncated=truncated)


def _read_metadata(path: Path, lines: list[str], start: int) -> tuple[dict[str, Any], int]:
    """The ``#`` metadata from line index ``start`` on, and the index of the first other
    line."""
    meta: dict[str, Any] = {}
    for i in range(start, len(lines)):
        line = lines[i]
        if not line.startswith("#"):
            return meta, i
        key, sep, value = line[1:].partition(":")
        if not sep:
            continue
        try:
            meta[key.strip()] = json.loads(value)
        except (json.JSONDecodeError, RecursionError):
            raise ConfigError(f"{path}: line {i + 1}: metadata is not valid JSON") from None
        except ValueError:  # json reads no integer of more than sys.get_int_max_str_digits()
            raise ConfigError(
                f"{path}: line {i + 1}: metadata holds an integer of more than "
                f"{sys.get_int_max_str_digits()} digits"
            ) from None
    return meta, len(lines)


_PLAUSIBLE = {"theta": (100.0, "rad"), "alpha": (100.0, "rad"), "V_cmd": (1e3, "V")}
"""Largest magnitude a logged sample can hold (far beyond any limit the runner enforces)."""


def _check_values(path: Path, data: dict[str, np.ndarray], phase: np.ndarray, *, first_line: int):
    """The sampled rows' angles and command are finite and of a plausible size."""
    control = phase != "stop"
    for name, (bound, unit) in _PLAUSIBLE.items():
        bad = np.flatnonzero(control & ~(np.abs(data[name]) <= bound))
        if bad.size:
            i = bad[0]
            raise ConfigError(
                f"{path}: line {first_line + i}: {name} = {data[name][i]:g} {unit} is not a "
                f"sample a rig run logs (finite, |{name}| <= {bound:g} {unit})"
            )


def _check_times(
    path: Path, t: np.ndarray, phase: np.ndarray, run: Any, *, first_line: int
) -> None:
    """The time stamps of one run: finite, increasing (the ``stop`` row may repeat the last
    one), without a gap of more than :data:`MAX_GAP_S` and 1000 periods, and stepping by
    the header's period (a log in milliseconds is refused)."""
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise ConfigError(f"{path}: line {first_line + bad[0]}: t = {t[bad[0]]} is not finite")
    control = phase != "stop"
    dt = np.diff(t)
    strict = control[1:]  # a step into a control row must be > 0; into the stop row >= 0
    back = np.flatnonzero(np.where(strict, dt <= 0, dt < 0))
    if back.size:
        i = back[0] + 1
        raise ConfigError(
            f"{path}: line {first_line + i}: t = {t[i]:.9g} s does not come after the "
            f"previous time stamp {t[i - 1]:.9g} s"
        )
    rate = run.get("rate_hz") if isinstance(run, dict) else None
    if rate is not None and not (is_real(rate) and 0 < rate < math.inf):
        raise ConfigError(f"{path}: run.rate_hz: must be finite and > 0, got {shown(rate)}")
    period = 1.0 / rate if rate is not None else None
    steps = dt[strict]
    if period and steps.size:
        typical = float(np.median(steps))
        if not 0.2 * period <= typical <= 100.0 * period:  # late loops skip ticks
            raise ConfigError(
                f"{path}: t steps by {typical:.6g} (median) but the header's rate "
                f"{rate:g} Hz means {period:.6g} s: t must be in seconds since the first "
                "sample"
            )
    max_gap = max(MAX_GAP_S, 1000 * period) if period else MAX_GAP_S
    if dt.size and float(np.max(dt)) > max_gap:
        i = int(np.argmax(dt)) + 1
        raise ConfigError(
            f"{path}: line {first_line + i}: t jumps by {dt[i - 1]:.6g} s after t = "
            f"{t[i - 1]:.6g} s (more than {max_gap:g} s): this is not the record of one run"
        )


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
    except (KeyError, TypeError, ValueError, OverflowError):
        raise ConfigError(f"{rlog.path}: header lacks a valid K / voltage_limit_V") from None
    return K, v_max
