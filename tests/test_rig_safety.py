"""Crash safety of rig runs (issue 10, section 1): what the amplifier sees and what is on disk
when the process is killed, flooded with signals, loses its out folder, or its rig raises.

The kill and signal tests run ``cltune rig --backend sim --real-time`` in a child process and
act on it from outside, as a user (or the kernel) would; the simulated board's amplifier is
the shared file of ``--board-file`` (plant.sim_board), whose watchdog runs in a third process.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from plant.errors import ConfigError, RigError
from plant.parameters import FlexibleLinkParams
from plant.rig import Measurement, SimulatedRig
from plant.sim_board import BoardState, read_board_file, start_watchdog_process
from tuner.cli._common import ExitCode
from tuner.control.cl_gains import CLGains
from tuner.control.gains_file import load_gains_file, write_gains_file
from tuner.hardware import log as log_module
from tuner.hardware.experiment import RunSpec
from tuner.hardware.log import LOG_COLUMNS, LogStream, read_log
from tuner.hardware.report import log_metrics
from tuner.hardware.runner import run_rig

TABLE1 = FlexibleLinkParams()
GOOD = CLGains(a1=108.0, a2=-75.33, a3=104.08, epsilon=0.3463, c0=0.9606)  # see test_runner
PASSED = {"verdict": "pass", "model": "test"}
CLI = [sys.executable, "-c", "import sys; from tuner.cli import main; sys.exit(main())"]


@pytest.fixture(scope="module")
def gains_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("gains") / "gains.json"
    write_gains_file(path, GOOD, TABLE1, validation=PASSED)
    return path


def _rig_child(gains: Path, out: Path, *extra: str, **popen) -> subprocess.Popen[bytes]:
    # A loaded test machine misses deadlines; these tests are not about them.
    argv = [*CLI, "rig", "--backend", "sim", "--real-time", "--max-misses", "1000000"]
    argv += [str(gains)]
    return subprocess.Popen(
        [*argv, "--out", str(out), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={**os.environ, "MPLBACKEND": "Agg"},
        **popen,
    )


def _wait_for_rows(log: Path, t_min: float, child: subprocess.Popen[bytes], timeout: float):
    """Poll the streamed log until a row with t >= t_min is on disk; that row's t."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        assert child.poll() is None, child.communicate()
        if log.exists():
            lines = [ln for ln in log.read_text().splitlines() if ln and ln[0].isdigit()]
            if lines and float(lines[-1].split(",")[0]) >= t_min:
                return float(lines[-1].split(",")[0])
        time.sleep(0.01)
    child.kill()
    raise AssertionError(f"no row with t >= {t_min} s in {log} after {timeout} s")


# --- the watchdog, in the rig and on the board file ------------------------------------------
def test_simulated_watchdog_puts_zero_volts_on_the_plant_when_writes_stop():
    """In-process model: after the timeout without a write the plant sees 0 V from the
    moment of expiry - the same motion as a rig that was written 0 V at that moment."""
    timeout = RunSpec(rate_hz=1000.0).watchdog_timeout
    assert timeout == pytest.approx(0.05)  # 10 periods at 1 kHz, but at least 50 ms
    assert RunSpec(rate_hz=100.0, filter_cutoff=50.0).watchdog_timeout == pytest.approx(0.1)
    assert RunSpec(rate_hz=5000.0).watchdog_timeout == 0.05
    dog = SimulatedRig(TABLE1)
    ref = SimulatedRig(TABLE1)
    with dog, ref:
        dog.start_sampling(1e-3, timeout)
        assert dog.write(3.0) == 3.0 and ref.write(3.0) == 3.0
        ref.wait_until(timeout)
        ref.write(0.0)
        for rig in (dog, ref):
            rig.wait_until(0.2)
            rig.read()
        assert dog.watchdog_expired_at == pytest.approx(timeout)
        assert dog.applied_voltage == 0.0
        np.testing.assert_allclose(dog.true_outputs(), ref.true_outputs(), rtol=0, atol=1e-12)
        assert abs(dog.true_outputs()[1]) > 1e-6  # the 3 V did move the hub: not vacuous
        with pytest.raises(RigError, match=r"watchdog expired at t = 0\.0500 s"):
            dog.write(1.0)
        assert dog.write(0.0) == 0.0  # 0 V is what the board holds anyway
    assert dog.applied_voltage == 0.0  # closed at 0 V
    dog.open()
    assert dog.watchdog_expired_at is None
    dog.close()


def test_writes_in_time_keep_the_watchdog_from_expiring():
    rig = SimulatedRig(TABLE1)
    with rig:
        rig.start_sampling(1e-3, 0.01)
        for k in range(200):  # 0.2 s of writes every 5 ms, inside the 10 ms timeout
            rig.wait_until(k * 0.005)
            rig.read()
            rig.write(1.0)
        assert rig.watchdog_expired_at is None and rig.applied_voltage == 1.0


def test_board_file_watchdog_process_expires_without_the_writer(tmp_path):
    """The watchdog process alone brings the board file to 0 V once writes stop."""
    path = tmp_path / "board"
    board = BoardState(path)
    board.arm(0.2)  # long enough that a loaded test machine keeps the reloads in time
    watcher = start_watchdog_process(path)
    try:
        for _ in range(40):  # 0.2 s of reloads every 5 ms: still running
            assert board.write(2.5)
            time.sleep(0.005)
        assert read_board_file(path).output_V == 2.5
        t_last = time.monotonic()
        assert watcher.wait(timeout=5.0) == 0
        snap = read_board_file(path)
        assert (snap.output_V, snap.state_name) == (0.0, "expired")
        assert time.monotonic() - t_last >= 0.2  # not before the timeout
        assert not board.write(1.0)  # expired: held at 0 V whatever is written
        assert read_board_file(path).output_V == 0.0 and read_board_file(path).expired
    finally:
        watcher.kill()
        board.close()


def test_a_clean_close_stops_the_board_watchdog(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    rig = SimulatedRig(loaded.params, board_file=tmp_path / "board")
    result = run_rig(rig, loaded, RunSpec(duration=0.2), tmp_path / "run")
    assert result.stop_written
    snap = read_board_file(tmp_path / "board")
    assert (snap.output_V, snap.state_name) == (0.0, "stopped")
    assert read_log(tmp_path / "run" / "log.csv").header["run"]["watchdog_timeout_s"] == 0.05


# --- kill -9: the board goes to 0 V, the streamed log keeps its rows -------------------------
@pytest.mark.slow
def test_sigkill_leaves_zero_volts_and_a_readable_truncated_log(gains_file, tmp_path):
    out, board = tmp_path / "run", tmp_path / "board"
    child = _rig_child(gains_file, out, "--duration", "5", "--board-file", str(board))
    t_seen = _wait_for_rows(out / "log.csv", 2.0, child, timeout=60)
    before = read_board_file(board)
    assert before.state_name == "running" and before.output_V != 0.0  # the motor is driven
    child.send_signal(signal.SIGKILL)
    t_kill = time.monotonic()
    assert child.wait(timeout=10) == -signal.SIGKILL
    timeout = read_board_file(board).timeout_s
    while not read_board_file(board).expired and time.monotonic() - t_kill < 2.0:
        time.sleep(0.001)
    waited = time.monotonic() - t_kill
    snap = read_board_file(board)
    assert (snap.output_V, snap.state_name) == (0.0, "expired")
    # the timeout plus the watchdog's poll and this one; the slack is for a loaded machine
    # (the watchdog is a separate process that the scheduler may keep waiting): what is
    # checked is that the board zeroes the output by itself soon after, not the latency
    assert waited < timeout + 0.5
    # Every row up to the last flush is on disk, and the reader takes it, saying so.
    rlog = read_log(out / "log.csv")
    assert rlog.truncated and "truncated log" in rlog.truncation_note
    t = rlog.column("t", control_only=False)
    assert t[-1] >= t_seen >= 2.0 and np.all(np.diff(t) > 0)
    # One run on its 1 ms grid: every tick is a row or counted as missed before one.
    ticks = t.size - 1 + rlog.column("missed_ticks").sum()
    assert abs(ticks - t[-1] / 1e-3) < 20
    assert not (out / "metrics.json").exists()


# --- signals ---------------------------------------------------------------------------------
def _complete_run(out: Path) -> dict:
    rlog = read_log(out / "log.csv")
    assert not rlog.truncated
    assert rlog.phase[-1] == "stop" and rlog.column("V_applied", control_only=False)[-1] == 0.0
    return json.loads((out / "metrics.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_burst_of_signals_stops_at_zero_volts_and_keeps_the_log(gains_file, tmp_path, sig):
    """400 signals 0.1 ms apart (the attack of the issue) cannot skip the stop or the log."""
    out = tmp_path / "run"
    child = _rig_child(gains_file, out, "--duration", "3")
    _wait_for_rows(out / "log.csv", 0.5, child, timeout=60)
    for _ in range(400):
        child.send_signal(sig)
        time.sleep(1e-4)
    assert child.wait(timeout=30) == ExitCode.INTERRUPTED, child.communicate()
    report = _complete_run(out)
    assert report["status"] == "interrupted" and signal.Signals(sig).name in report["message"]


@pytest.mark.slow
def test_sigint_stops_a_run_started_with_sigint_ignored(gains_file, tmp_path):
    """`cltune rig ... &` from a script starts with SIGINT ignored; kill -INT must stop it."""
    out = tmp_path / "run"
    child = _rig_child(
        gains_file,
        out,
        "--duration",
        "3",
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    _wait_for_rows(out / "log.csv", 0.5, child, timeout=60)
    child.send_signal(signal.SIGINT)
    assert child.wait(timeout=30) == ExitCode.INTERRUPTED
    assert _complete_run(out)["status"] == "interrupted"


class _ExitingRig(SimulatedRig):
    """Its read raises a BaseException that is not an Exception, at t = 0.05 s."""

    def __init__(self, *args, exc: BaseException, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.exc = exc

    def read(self) -> Measurement:
        m = super().read()
        if m.t >= 0.05:
            raise self.exc
        return m


@pytest.mark.parametrize("exc", [SystemExit(3), GeneratorExit()])
def test_system_exit_from_the_rig_still_stops_and_logs(gains_file, tmp_path, exc):
    loaded = load_gains_file(gains_file)
    rig = _ExitingRig(loaded.params, exc=exc)
    result = run_rig(rig, loaded, RunSpec(duration=1.0), tmp_path)
    assert result.status == "fault" and not result.record_elsewhere
    assert type(exc).__name__ in result.message
    assert rig.applied_voltage == 0.0
    assert _complete_run(tmp_path)["status"] == "fault"


# --- an out folder that goes away during the run ---------------------------------------------
class _FolderThief(SimulatedRig):
    """At t = 0.2 s moves the out folder away and puts a file in its place."""

    def __init__(self, *args, out: Path, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.out = out

    def read(self) -> Measurement:
        m = super().read()
        if m.t >= 0.2 and not self.out.with_suffix(".moved").exists():
            self.out.rename(self.out.with_suffix(".moved"))
            self.out.write_text("not a folder")
        return m


def test_unwritable_out_folder_sends_the_record_to_the_rescue_folder(
    gains_file, tmp_path, monkeypatch
):
    monkeypatch.setenv("CLTUNE_RESCUE_DIR", str(tmp_path / "rescue"))
    loaded = load_gains_file(gains_file)
    out = tmp_path / "run"
    rig = _FolderThief(loaded.params, out=out)
    result = run_rig(rig, loaded, RunSpec(duration=1.0), out)
    assert result.record_elsewhere
    assert result.rescued_to and Path(result.rescued_to).parent == tmp_path / "rescue"
    assert result.rescued_to in result.message and str(out) in result.message
    rescued = Path(result.rescued_to)
    assert {p.name for p in rescued.iterdir()} == {"log.csv", "metrics.json", "compare.png"}
    rlog = read_log(rescued / "log.csv")
    assert not rlog.truncated and rlog.n_control == RunSpec(duration=1.0).n_samples
    assert rlog.header["rescued"]["out"] == str(out)
    assert json.loads((rescued / "metrics.json").read_text())["record_elsewhere"] is True
    assert rig.applied_voltage == 0.0


def test_rescue_exit_code_is_distinct_and_listed():
    from tuner.cli._common import EXIT_MEANINGS, ExitCode

    assert ExitCode.RECORD_ELSEWHERE == 7
    others = {int(c) for n, c in ExitCode.__members__.items() if n != "RECORD_ELSEWHERE"}
    assert 7 not in others and "rescue folder" in EXIT_MEANINGS["RECORD_ELSEWHERE"]


# --- the stream ------------------------------------------------------------------------------
def _header() -> dict:
    return {"run": {"rate_hz": 1000.0, "experiment": "step"}}


def _line(k: int) -> str:
    row = [k * 1e-3, 0.1, 0.0, 1.0, 1.0, 1e-5, 0.0, 0.0, 3, 0.0, 0]
    return log_module.format_row(row, "control")


def test_stream_flushes_rows_within_100_ms_and_closes_with_a_footer(tmp_path):
    path = tmp_path / "log.csv"
    stream = LogStream(path, _header())
    assert path.read_text().splitlines()[-1] == ",".join(LOG_COLUMNS)  # preamble at once
    for k in range(50):
        stream.put(_line(k))
    time.sleep(0.1)
    rows = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    assert len(rows) == 1 + 50  # header row + every row put, before any close
    early = read_log(path)
    assert early.truncated and early.n_control == 50
    stream.close({"status": {"status": "completed"}})
    rlog = read_log(path)
    assert not rlog.truncated and rlog.n_control == 50
    assert rlog.header["stream"]["rows_dropped"] == 0 and stream.complete


def test_dropped_stream_rows_are_counted_and_the_log_rewritten_whole(
    gains_file, tmp_path, monkeypatch
):
    monkeypatch.setattr(log_module, "QUEUE_ROWS", 1)
    loaded = load_gains_file(gains_file)
    spec = RunSpec(duration=1.0)
    result = run_rig(SimulatedRig(loaded.params), loaded, spec, tmp_path)
    rlog = read_log(tmp_path / "log.csv")
    assert rlog.header["stream"]["rows_dropped"] > 0  # the simulated-time loop outran it
    assert "dropped from the stream" in rlog.header["stream_rewritten"]
    assert rlog.n_control == spec.n_samples and not rlog.truncated
    assert result.status in ("completed", "not settled")


def test_log_records_the_voltage_the_rig_applied(gains_file, tmp_path):
    applied: list[float] = []

    class Recording(SimulatedRig):
        def write(self, volts: float) -> float:
            applied.append(super().write(volts))
            return applied[-1]

    loaded = load_gains_file(gains_file)
    run_rig(Recording(loaded.params), loaded, RunSpec(duration=0.5), tmp_path)
    logged = read_log(tmp_path / "log.csv").column("V_applied", control_only=False)
    np.testing.assert_array_equal(logged, applied)  # every control write and the stop
    assert max(abs(v) for v in applied) <= loaded.voltage_limit_V


def test_voltage_limit_above_the_amplifier_is_refused_before_the_rig_opens(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    rig = SimulatedRig(loaded.params, max_output_V=3.0)
    with pytest.raises(ConfigError, match=r"voltage_limit_V: .* 4.2 V exceeds .* 3 V"):
        run_rig(rig, loaded, RunSpec(), tmp_path / "run")
    assert not (tmp_path / "run").exists() and not rig._is_open


# --- logs that are not one run, and truncated ones -------------------------------------------
@pytest.fixture(scope="module")
def good_log(gains_file, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("log")
    loaded = load_gains_file(gains_file)
    run_rig(SimulatedRig(loaded.params), loaded, RunSpec(duration=0.3), out)
    return out / "log.csv"


def _with_t(path: Path, dest: Path, change) -> Path:
    """A copy of the log at ``path`` with its t cells mapped by ``change(i, t)``."""
    out = []
    for ln in path.read_text().splitlines(keepends=True):
        if ln[0].isdigit() or ln.startswith("-"):
            cells = ln.split(",")
            cells[0] = change(len(out), float(cells[0]))
            ln = ",".join(cells)
        out.append(ln)
    dest.write_text("".join(out))
    return dest


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda i, t: "nan" if i == 140 else repr(t), r"line \d+: t = nan is not finite"),
        (lambda i, t: repr(t * 1e3), r"header's rate 1000 Hz .* must be in seconds"),
        (lambda i, t: repr(t + 1e9 * (i > 140)), r"t jumps by 1e\+09 s .* not the record"),
        (lambda i, t: repr(t if i != 100 else 0.0), r"does not come after"),
    ],
    ids=["nan", "milliseconds", "gap", "backwards"],
)
def test_logs_whose_time_stamps_are_not_one_run_are_refused(good_log, tmp_path, change, match):
    bad = _with_t(good_log, tmp_path / "bad.csv", change)
    with pytest.raises(ConfigError, match=match):
        read_log(bad)


def test_a_log_cut_mid_row_is_read_as_truncated(good_log, tmp_path):
    text = good_log.read_text()
    rows_start = text.index("\n", text.index("t,theta")) + 1
    cut = tmp_path / "cut.csv"
    cut.write_text(text[: rows_start + 1000 + 7])  # ends in the middle of a row
    rlog = read_log(cut)
    full = read_log(good_log)
    assert rlog.truncated and 0 < rlog.n_control < full.n_control
    np.testing.assert_array_equal(rlog.column("t"), full.column("t")[: rlog.n_control])


def test_deeply_nested_metadata_is_one_line(good_log, tmp_path):
    lines = good_log.read_text().splitlines(keepends=True)
    lines.insert(1, "# deep: " + "[" * 100000 + "]" * 100000 + "\n")
    bad = tmp_path / "deep.csv"
    bad.write_text("".join(lines))
    with pytest.raises(ConfigError, match="line 2: metadata is not valid JSON"):
        read_log(bad)


def test_rig_refuses_a_negative_seed(cli, gains_file, tmp_path):
    out = tmp_path / "run"
    code, _, err = cli(
        ["rig", "--backend", "sim", str(gains_file), "--seed", "-1", "--out", str(out)]
    )
    assert code == 2 and "--seed" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


_CELLS = st.sampled_from(
    ["nan", "inf", "-inf", "1e308", "-1e308", "1" * 400, "", "x", "0", "-0.0", "1e-320", "3"]
)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    edits=st.lists(
        st.tuples(st.integers(0, 10**6), st.integers(0, len(LOG_COLUMNS) - 1), _CELLS),
        max_size=4,
    ),
    cut=st.one_of(st.none(), st.integers(0, 10**7)),
)
def test_any_damaged_log_is_read_or_refused_in_one_line(
    good_log_text, tmp_path_factory, edits, cut
):
    """Cells replaced by odd tokens, or the file cut anywhere: ``read_log`` returns a log
    whose time stamps are finite and increasing, or refuses it with a ConfigError; so does
    the step metrics of what it returned. Nothing else (no traceback)."""
    lines = good_log_text.splitlines(keepends=True)
    body = [i for i, ln in enumerate(lines) if ln[:1].isdigit()]
    for row, col, token in edits:
        i = body[row % len(body)]
        cells = lines[i].rstrip("\n").split(",")
        cells[col] = token
        lines[i] = ",".join(cells) + "\n"
    text = "".join(lines)
    if cut is not None:
        text = text[: cut % (len(text) + 1)]
    path = tmp_path_factory.mktemp("damaged") / "log.csv"
    path.write_text(text)
    try:
        rlog = read_log(path)
    except ConfigError as exc:
        assert "\n" not in str(exc)
        return
    t = rlog.column("t", control_only=False)
    assert np.all(np.isfinite(t)) and np.all(np.diff(t) >= 0)
    if "# status: " not in text:  # the footer was cut off
        assert rlog.truncated
    assert np.all(np.abs(rlog.column("theta")) <= 100) and np.all(np.isfinite(rlog.column("V_cmd")))
    try:
        log_metrics(rlog)
    except ConfigError as exc:
        assert "\n" not in str(exc)


@pytest.fixture(scope="module")
def good_log_text(good_log) -> str:
    return good_log.read_text()


def test_a_run_the_machine_cannot_hold_is_refused_up_front(gains_file, tmp_path, monkeypatch, cli):
    """rig --duration 1e9 (73 TiB in the issue) is refused by the log-size bound; a run that
    fits the log but not the memory by the memory estimate; neither leaves a folder."""
    out = tmp_path / "run"
    argv = ["rig", "--backend", "sim", str(gains_file), "--duration", "1e9"]
    code, _, err = cli([*argv, "--out", str(out)])
    assert code == 2 and err.count("\n") == 1 and "--duration: at most 10737 s" in err
    import plant.resources

    monkeypatch.setattr(plant.resources, "available_memory_bytes", lambda: 10 * 1024**2)
    loaded = load_gains_file(gains_file)
    with pytest.raises(ConfigError, match=r"duration: needs about 39\.1 MiB for a run of 20001"):
        run_rig(SimulatedRig(loaded.params), loaded, RunSpec(duration=20.0), out)
    assert not out.exists()
