"""Writers that never clobber, a rig record that is never lost, caps and signals (issue 19,
items 4-6): one output check for every writer (plant._io.check_target), the tune's folder
written as a set, the rig's rescue and exit code, the simulated rig's step budget, stop
signals for every command, the simulated board's watchdog on the board's clock and
supervised, and the JIT folders removed."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from _shared import GOOD, PASSED, TABLE1, V1_FILE

from plant._io import atomic_write_bytes, atomic_write_json, check_target, open_for_writing
from plant.errors import ConfigError
from plant.rig import Measurement, SimulatedRig
from plant.sim_board import BoardState, read_board_file, start_watchdog_process
from tuner.cli._common import RIG_EXIT, ExitCode
from tuner.control.gains_file import load_gains_file, write_gains_file
from tuner.hardware import report as report_module
from tuner.hardware.experiment import RunSpec
from tuner.hardware.log import read_log
from tuner.hardware.runner import run_rig
from tuner.tuning import shipping

CLI = [sys.executable, "-c", "import sys; from tuner.cli import main; sys.exit(main())"]


def _error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


# --- one check for every writer -----------------------------------------------------------
def _specials(tmp_path: Path) -> dict[str, Path]:
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    link = tmp_path / "link.json"
    link.symlink_to(victim)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    folder = tmp_path / "folder"
    folder.mkdir()
    return {"link": link, "fifo": fifo, "folder": folder, "device": Path(os.devnull)}


@pytest.mark.parametrize("kind", ["link", "fifo", "folder", "device"])
def test_every_writer_refuses_links_and_special_files(tmp_path, kind):
    target = _specials(tmp_path)[kind]
    why = "is a symbolic link" if kind == "link" else "cltune replaces only regular files"
    for write in (
        lambda p: atomic_write_bytes(p, b"x"),
        lambda p: atomic_write_json(p, {"a": 1}),
        lambda p: os.close(open_for_writing(p)),
    ):
        with pytest.raises(ConfigError, match=why):
            write(target)
    with pytest.raises(ConfigError, match=f"^out: {target} "):
        check_target(target, "out")
    assert (tmp_path / "victim.txt").read_text() == "keep me"
    assert os.path.exists(os.devnull) and not Path(os.devnull).is_file()


@pytest.fixture
def log_file(tmp_path) -> Path:
    log = tmp_path / "log.csv"
    log.write_text("# cltune rig log, format 2\n")
    return log


def test_identify_out_refuses_a_gains_file_its_log_a_device_and_a_link(
    cli, gains_file, log_file, tmp_path
):
    gains = tmp_path / "gains.json"
    gains.write_bytes(gains_file.read_bytes())
    link = tmp_path / "p.toml"
    link.symlink_to(gains)
    cases = [
        ([str(gains)], "exists and is not a file this command wrote; pass --force"),
        ([str(log_file), "--force"], f"is the input {log_file}"),
        ([os.devnull, "--force"], "is a character device; cltune replaces only regular files"),
        ([str(link), "--force"], "is a symbolic link"),
    ]
    for out, why in cases:
        code, _, err = cli(["identify", str(log_file), "--out", *out])
        assert code == 2 and why in _error_line(err) and "--out: " in err, err
    assert gains.read_bytes() == gains_file.read_bytes()
    assert log_file.read_text() == "# cltune rig log, format 2\n"
    assert link.is_symlink()


def test_identify_replaces_a_parameters_file_it_wrote(tmp_path):
    from tuner.cli.hardware import _identify_wrote

    ours = TABLE1.to_toml(tmp_path / "params.toml")
    theirs = tmp_path / "other.toml"
    theirs.write_text("[parameters]\n")
    assert _identify_wrote(ours) and not _identify_wrote(theirs)
    assert _identify_wrote(tmp_path / "params.identify.json")


def test_migrate_and_export_refuse_a_device_even_with_force(cli, gains_file, tmp_path):
    code, _, err = cli(["migrate", str(V1_FILE), "--out", os.devnull, "--force"])
    assert code == 2 and "--out: /dev/null exists and is a character device" in err
    out = tmp_path / "export"
    out.mkdir()
    (out / "cltune_gains.py").symlink_to(gains_file)
    before = gains_file.read_bytes()
    argv = ["export", str(gains_file), "--to", "python", "--out", str(out), "--force"]
    code, _, err = cli(argv)
    assert code == 2 and "is a symbolic link" in _error_line(err)
    assert gains_file.read_bytes() == before


def _rig_argv(gains: Path, out: Path, *extra: str) -> list[str]:
    return ["rig", str(gains), "--backend", "sim", "--out", str(out), "--duration", "0.2",
            *extra]  # fmt: skip


def test_rig_board_file_must_be_new_or_a_board_file(cli, gains_file, tmp_path):
    gains = tmp_path / "gains.json"
    gains.write_bytes(gains_file.read_bytes())
    link = tmp_path / "board-link"
    link.symlink_to(gains)
    for board, why in (
        (gains, "exists and is not a board file (it would be overwritten)"),
        (link, "is a symbolic link"),
    ):
        code, _, err = cli(_rig_argv(gains, tmp_path / "run", "--board-file", str(board)))
        assert code == 2 and f"--board-file: {board}" in _error_line(err) and why in err
        assert not (tmp_path / "run").exists()
    assert gains.read_bytes() == gains_file.read_bytes()


@pytest.mark.slow
def test_rig_board_file_is_made_and_reused(cli, gains_file, tmp_path):
    """A new path becomes a board file, which a later run may reuse."""
    gains = gains_file
    board = tmp_path / "board"
    for i in range(2):
        code, _, err = cli(_rig_argv(gains, tmp_path / f"run{i}", "--board-file", str(board)))
        assert code in (0, 6), err
        assert read_board_file(board).state_name == "stopped"


def test_rig_out_never_writes_through_a_planted_link_nor_over_a_tunes_files(
    cli, gains_file, tmp_path
):
    out = tmp_path / "run"
    out.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    (out / "log.csv").symlink_to(victim)
    code, _, err = cli(_rig_argv(gains_file, out))
    assert code == 2 and f"--out: {out / 'log.csv'} is a symbolic link" in _error_line(err)
    assert victim.read_text() == "keep me" and (out / "log.csv").is_symlink()
    # a tune's folder: its metrics.json is not the rig's to replace
    tune = tmp_path / "tune"
    tune.mkdir()
    (tune / "gains.json").write_bytes(gains_file.read_bytes())
    (tune / "metrics.json").write_text('{"tune": 1}')
    code, _, err = cli(_rig_argv(tune / "gains.json", tune))
    assert code == 2 and "is another command's folder (it holds gains.json)" in _error_line(err)
    assert (tune / "metrics.json").read_text() == '{"tune": 1}'
    assert sorted(p.name for p in tune.iterdir()) == ["gains.json", "metrics.json"]


# --- the tune's set -----------------------------------------------------------------------
def _old_set(out: Path) -> dict[str, bytes]:
    out.mkdir()
    for name in ("gains.json", "report.md", "metrics.json"):
        (out / name).write_bytes(f"old {name}".encode())
    return {p.name: p.read_bytes() for p in out.iterdir()}


def _outcome(out: Path) -> shipping.TuneOutcome:
    return shipping.TuneOutcome(out=out, shipped=True, result=None, gains_written=True, summary="")


def test_a_failure_mid_set_leaves_the_old_set_whole(tmp_path, monkeypatch):
    out = tmp_path / "tune"
    before = _old_set(out)
    real_write = shipping.write_gains_file

    def job(stage: Path) -> shipping.TuneOutcome:
        real_write(stage / "gains.json", GOOD, TABLE1, validation=PASSED)
        (stage / "report.md").write_text("new report")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # metrics.json: disk full

    with pytest.raises(OSError, match="No space left"):
        shipping.write_set(out, job, lambda _: None)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["tune"]  # no temporary folder left


def test_a_set_is_renamed_in_with_the_gains_last(tmp_path, monkeypatch):
    out = tmp_path / "tune"
    _old_set(out)
    moved: list[str] = []
    real_replace = os.replace
    monkeypatch.setattr(
        shipping.os, "replace", lambda a, b: (moved.append(Path(b).name), real_replace(a, b))
    )

    def job(stage: Path) -> shipping.TuneOutcome:
        assert (stage / "gains.json").read_bytes() == b"old gains.json"  # to compare with
        for name in ("metrics.json", "gains.json", "report.md"):
            (stage / name).write_text(f"new {name}")
        return _outcome(stage)

    outcome = shipping.write_set(out, job, lambda _: None)
    assert outcome.out == out and moved[-1] == "gains.json" and len(moved) == 3
    assert (out / "report.md").read_text() == "new report.md"
    assert (out / "gains.json").read_text() == "new gains.json"
    assert [p.name for p in tmp_path.iterdir()] == ["tune"]


def test_a_set_goes_into_the_folder_an_out_link_names(tmp_path):
    real = tmp_path / "elsewhere" / "tune"
    real.mkdir(parents=True)
    out = tmp_path / "tune-link"
    out.symlink_to(real, target_is_directory=True)

    def job(stage: Path) -> shipping.TuneOutcome:
        (stage / "gains.json").write_text("new")
        return _outcome(stage)

    assert shipping.write_set(out, job, lambda _: None).out == out
    assert (real / "gains.json").read_text() == "new" and out.is_symlink()
    assert sorted(p.name for p in real.parent.iterdir()) == ["tune"]


def test_a_failed_validation_is_not_kept_over_a_validated_result(tmp_path):
    path = tmp_path / "gains.json"
    notes: list[str] = []
    write_gains_file(path, GOOD, TABLE1, validation={**PASSED, "verdict": "fail", "reason": "x"})
    assert shipping.existing_gains(path, notes.append) is None
    assert notes == ["tune: existing gains.json failed its validation and will be replaced"]
    write_gains_file(path, GOOD, TABLE1)
    assert shipping.existing_gains(path, notes.append) is None and "records no" in notes[-1]
    write_gains_file(path, GOOD, TABLE1, validation=PASSED)
    assert shipping.existing_gains(path, notes.append) is not None


def test_tune_refuses_a_rig_folder_before_any_work(cli, tmp_path):
    out = tmp_path / "rig"
    out.mkdir()
    (out / "log.csv").write_text("rig")
    (out / "metrics.json").write_text("rig metrics")
    code, _, err = cli(["tune", "--out", str(out)])
    assert code == 2 and "holds log.csv, another command's record" in _error_line(err)
    assert (out / "metrics.json").read_text() == "rig metrics"


@pytest.mark.slow
def test_tune_on_a_full_disk_keeps_the_old_set_and_replaces_a_failed_validation(
    tmp_path, monkeypatch, capsys
):
    """End to end (a tiny tune, twice): ENOSPC while the set is written leaves the folder's
    earlier set byte for byte; a gains.json with a failed validation is replaced by the
    validated result, not kept with the result in gains.new.json."""
    from _cli import run_cli
    from _configs import TINY_WEIGHTED

    import plant._io as io_module

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_WEIGHTED)
    out = tmp_path / "tune"
    code, _, err = run_cli(["tune", "--config", str(cfg), "--out", str(out), "-q"], capsys)
    assert code == 0, err
    doc = json.loads((out / "gains.json").read_text())
    doc["validation"] = {**doc["validation"], "verdict": "fail", "reason": "edited"}
    (out / "gains.json").write_text(json.dumps(doc))
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    real = io_module.atomic_write_bytes

    def full_disk(path, data):
        if Path(path).name == "report.md":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(path, data)

    monkeypatch.setattr(io_module, "atomic_write_bytes", full_disk)
    code, _, err = run_cli(["tune", "--config", str(cfg), "--out", str(out), "-q"], capsys)
    assert code == 2 and "No space left on device" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.toml", "tune"]
    monkeypatch.setattr(io_module, "atomic_write_bytes", real)
    code, _, err = run_cli(["tune", "--config", str(cfg), "--out", str(out)], capsys)
    assert code == 0, err
    assert "existing gains.json failed its validation and will be replaced" in err
    assert load_gains_file(out / "gains.json").validation["verdict"] == "pass"
    assert not (out / "gains.new.json").exists()


# --- the rig's record ---------------------------------------------------------------------
def _fail_stream(monkeypatch):
    """The out folder's log cannot be completed (a full disk or ``ulimit -f``)."""
    from tuner.hardware import log as log_module

    real_close = log_module.LogStream.close

    def close(self, footer):
        real_close(self, footer)
        self.error = f"writing {self.path}: File too large"

    monkeypatch.setattr(log_module.LogStream, "close", close)


def test_a_log_that_cannot_be_completed_goes_to_the_temp_dir_when_the_rescue_is_full(
    gains_file, tmp_path, monkeypatch
):
    _fail_stream(monkeypatch)
    full = tmp_path / "full"
    full.write_text("not a folder")  # the rescue folders cannot be made
    monkeypatch.setenv("CLTUNE_RESCUE_DIR", str(full / "rescue"))
    monkeypatch.setenv("XDG_STATE_HOME", str(full / "state"))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    loaded = load_gains_file(gains_file)
    result = run_rig(SimulatedRig(loaded.params), loaded, RunSpec(duration=0.5), tmp_path / "run")
    assert result.record_elsewhere
    rescued = Path(result.rescued_to)
    assert rescued.parent == tmp_path / "tmp" / "cltune-rescue" and str(rescued) in result.message
    rlog = read_log(rescued / "log.csv")
    assert not rlog.truncated and rlog.phase[-1] == "stop"
    assert rlog.n_control == RunSpec(duration=0.5).n_samples


def test_a_record_no_folder_takes_still_exits_7_and_says_so(
    gains_file, tmp_path, monkeypatch, capsys
):
    _fail_stream(monkeypatch)
    monkeypatch.setattr(report_module, "rescue_bases", lambda: [tmp_path / "nowhere"])
    real = report_module.atomic_write_text

    def refuse(path, text):
        if Path(path).parent.parent == tmp_path / "nowhere":
            raise OSError(errno.EFBIG, os.strerror(errno.EFBIG))
        return real(path, text)

    monkeypatch.setattr(report_module, "atomic_write_text", refuse)
    loaded = load_gains_file(gains_file)
    result = run_rig(SimulatedRig(loaded.params), loaded, RunSpec(duration=0.3), tmp_path / "run")
    assert result.record_elsewhere and result.rescued_to is None
    assert "LOST" in result.message and "File too large" in result.message
    # the command does not claim the folder holds the record
    from _cli import run_cli

    code, out, _ = run_cli(_rig_argv(gains_file, tmp_path / "cli"), capsys)
    assert code == ExitCode.RECORD_ELSEWHERE == 7
    assert out.splitlines()[-1] == (
        f"wrote {tmp_path / 'cli'}/log.csv (incomplete: the rest of the record is lost)"
    )


@pytest.mark.slow
def test_a_closed_stdout_keeps_the_rig_runs_exit_code(gains_file, tmp_path):
    out = tmp_path / "run"
    argv = [*CLI, *_rig_argv(gains_file, out, "--duration", "1.0")]
    r, w = os.pipe()
    os.close(r)  # the reader is gone before the first line
    child = subprocess.run(argv, stdout=w, stderr=subprocess.PIPE, timeout=120, check=False)
    os.close(w)
    rlog = read_log(out / "log.csv")
    status = rlog.header["status"]
    assert child.returncode == RIG_EXIT[status["status"]] != 2, child.stderr
    assert not rlog.truncated and (out / "metrics.json").exists()
    assert b"Traceback" not in child.stderr and b"Exception ignored" not in child.stderr


# --- caps ---------------------------------------------------------------------------------
def test_an_implausible_friction_is_refused_up_front(cli, gains_file, tmp_path):
    code, _, err = cli(_rig_argv(gains_file, tmp_path / "run", "--coulomb", "1e9"))
    assert code == 2 and "--coulomb: must be finite and in [0, 1], got 1000000000.0" in _error_line(
        err
    )
    code, _, err = cli(_rig_argv(gains_file, tmp_path / "run", "--coulomb", "0.95"))
    line = _error_line(err)
    assert code == 2 and line.startswith("cltune rig: error: --coulomb: 0.95 N m")
    assert "RK4 steps per simulated second, more than the budget" in line
    assert not (tmp_path / "run").exists()


# --- the simulated board's watchdog -------------------------------------------------------
def test_the_board_watchdog_runs_on_the_boards_clock(tmp_path):
    """Simulated time: wall-clock pauses longer than the timeout between writes are not
    missed writes; the board's clock moving past the timeout without a write is."""
    board = BoardState(tmp_path / "board", simulated_clock=True)
    board.arm(0.05, now=0.0)
    watcher = start_watchdog_process(tmp_path / "board")
    try:
        for k in range(1, 6):  # 1 ms of board time per write, 80 ms of wall time
            time.sleep(0.08)
            board.tick(k * 1e-3)
            assert board.write(1.0, k * 1e-3)
        assert watcher.poll() is None and read_board_file(tmp_path / "board").output_V == 1.0
        board.tick(0.2)  # 195 ms of board time without a write
        assert watcher.wait(timeout=5) == 0
        assert read_board_file(tmp_path / "board").state_name == "expired"
    finally:
        watcher.kill()
        board.close()


def test_the_board_watchdog_never_acts_on_a_half_written_record(tmp_path):
    """A write in progress (seq odd: the writer packs a double byte by byte and may be
    paused in it) whose reload time looks ten seconds old is not a missed write; the same
    record once written whole is."""
    import struct

    from plant import sim_board

    board = BoardState(tmp_path / "board")  # real time
    board.arm(2.0)  # a pause of the test machine up to ~2 s cannot fire the watchdog
    watcher = start_watchdog_process(tmp_path / "board")
    try:
        assert board.write(1.0)
        board._begin()  # the writer is half-way through a write ...
        struct.pack_into("<d", board._map, 16, time.monotonic() - 10.0)  # last_reload
        time.sleep(0.2)  # ... whose torn reload time is 5 timeouts old: not acted on
        assert watcher.poll() is None and not read_board_file(tmp_path / "board").expired
        board._end()  # the record is whole and ten seconds old: expired
        assert watcher.wait(timeout=5) == 0
        assert read_board_file(tmp_path / "board").state_name == "expired"
        assert sim_board.RECORD.size == len((tmp_path / "board").read_bytes())
    finally:
        watcher.kill()
        board.close()


def test_the_board_watchdog_expires_a_writer_stopped_inside_a_write(tmp_path):
    """A writer stopped (Ctrl-Z) half-way through a write leaves seq odd for good: once the
    write has been in progress for longer than the timeout, the board is at 0 V."""
    board = BoardState(tmp_path / "board")  # real time
    board.arm(0.05)
    watcher = start_watchdog_process(tmp_path / "board")
    try:
        assert board.write(3.0)
        t0 = time.monotonic()
        board._begin()  # ... and never ends the write
        assert watcher.wait(timeout=5) == 0
        assert time.monotonic() - t0 >= 0.05  # not before the timeout
        snap = read_board_file(tmp_path / "board")
        assert snap.expired and snap.state_name == "expired"
    finally:
        watcher.kill()
        board.close()


@pytest.mark.parametrize("mid_write", [False, True])
def test_the_board_watchdog_sets_zero_volts_when_its_owner_dies(tmp_path, mid_write):
    """The owner (a process on simulated time, whose clock stops with it) is killed, also
    half-way through a write (seq left odd for good): the watchdog does not wait for a board
    clock that no longer moves, nor for a write that will never end."""
    path = tmp_path / "board"
    code = (
        "import os, sys, time; sys.path.insert(0, sys.argv[2]);"
        "from plant.sim_board import BoardState, start_watchdog_process;"
        "b = BoardState(sys.argv[1], simulated_clock=True); b.arm(0.05, 0.0);"
        "w = start_watchdog_process(sys.argv[1]); b.write(2.0, 0.001);"
        + ("b._begin();" if mid_write else "")
        + "print(w.pid, flush=True); time.sleep(60)"
    )
    owner = subprocess.Popen(
        [sys.executable, "-c", code, str(path), str(Path(__file__).parents[1])],
        stdout=subprocess.PIPE,
    )
    try:
        watcher_pid = int(owner.stdout.readline())
        assert read_board_file(path).output_V == 2.0
        owner.kill()
        owner.wait(timeout=5)
        t_end = time.monotonic() + 5
        while not read_board_file(path).expired and time.monotonic() < t_end:
            time.sleep(0.005)
        assert (read_board_file(path).output_V, read_board_file(path).state_name) == (
            0.0,
            "expired",
        )
    finally:
        owner.kill()
    with pytest.raises(ProcessLookupError):
        for _ in range(500):  # the watchdog ends after it fired (a zombie is reaped by init)
            os.kill(watcher_pid, 0)
            time.sleep(0.01)


class _WatchdogKiller(SimulatedRig):
    """Kills its own board watchdog process at t = 0.1 s."""

    def read(self) -> Measurement:
        m = super().read()
        if m.t >= 0.1 and self._watcher is not None and self._watcher.poll() is None:
            self._watcher.kill()
            self._watcher.wait()
        return m


def test_a_run_whose_board_watchdog_dies_stops_at_zero_volts(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    rig = _WatchdogKiller(loaded.params, board_file=tmp_path / "board")
    result = run_rig(rig, loaded, RunSpec(duration=1.0), tmp_path / "run")
    assert result.status == "fault" and "watchdog process" in result.message
    assert result.stop_written
    snap = read_board_file(tmp_path / "board")
    assert (snap.output_V, snap.state_name) == (0.0, "stopped")
    rlog = read_log(tmp_path / "run" / "log.csv")
    assert rlog.phase[-1] == "stop" and rlog.column("V_applied", control_only=False)[-1] == 0.0
    assert rlog.column("t")[-1] < 0.2


class _SlowStep(SimulatedRig):
    """One integration step at t = 0.1 s takes 150 ms of wall time (a loaded machine)."""

    def read(self) -> Measurement:
        m = super().read()
        if abs(m.t - 0.1) < 5e-4:
            time.sleep(0.15)
        return m


def test_a_slow_step_in_simulated_time_is_no_missed_write(gains_file, tmp_path):
    """The issue's faults at t = 3.265 s ("no write for 50 ms"): a simulated-time run whose
    step takes longer in wall time than the watchdog's timeout wrote on time on the board's
    clock."""
    loaded = load_gains_file(gains_file)
    rig = _SlowStep(loaded.params, board_file=tmp_path / "board")
    result = run_rig(rig, loaded, RunSpec(duration=0.5), tmp_path / "run")
    assert result.status != "fault", result.message
    assert read_board_file(tmp_path / "board").state_name == "stopped"


# --- signals ------------------------------------------------------------------------------
def _wait_for_rows(log: Path, child: subprocess.Popen[bytes], timeout: float = 60) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        assert child.poll() is None, child.communicate()
        if log.exists() and any(ln[:1].isdigit() for ln in log.read_text().splitlines()):
            return
        time.sleep(0.01)
    child.kill()
    raise AssertionError(f"no rows in {log}")


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGQUIT, signal.SIGUSR1])
def test_every_stop_signal_ends_a_rig_run_at_zero_volts_with_its_log(gains_file, tmp_path, sig):
    out = tmp_path / "run"
    argv = [*CLI, "rig", "--backend", "sim", "--real-time", "--max-misses", "1000000"]
    argv += [str(gains_file), "--out", str(out), "--duration", "5"]
    child = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _wait_for_rows(out / "log.csv", child)
    child.send_signal(sig)
    assert child.wait(timeout=30) == ExitCode.INTERRUPTED, child.communicate()
    rlog = read_log(out / "log.csv")
    assert not rlog.truncated and rlog.phase[-1] == "stop"
    assert rlog.column("V_applied", control_only=False)[-1] == 0.0
    assert signal.Signals(sig).name in rlog.header["status"]["message"]


def _jit_dirs(pid: int) -> list[Path]:
    """The private folders (JIT, compiled closed loop) of process ``pid``."""
    tmp = Path(tempfile.gettempdir())
    return [*tmp.glob(f"cltune-jit-{pid}-*"), *tmp.glob(f"cltune-native-{pid}-*")]


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGINT])
def test_a_stop_signal_ends_a_tune_with_exit_130_and_no_jit_folder(tmp_path, sig):
    """Sent once the first start runs (after the JIT compile: while the compiler runs, the C
    library's system() ignores SIGINT and SIGQUIT, see docs/design.md section 6)."""
    out = tmp_path / "tune"
    (tmp_path / "no-cache").write_text("")  # the compiled-code cache cannot be made here:
    env = {**os.environ, "CLTUNE_CACHE_DIR": str(tmp_path / "no-cache" / "x")}  # scratch
    child = subprocess.Popen(
        [*CLI, "tune", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env
    )
    lines: list[bytes] = []
    while not any(b"start 1" in ln for ln in lines):
        line = child.stderr.readline()
        assert line, (child.wait(), b"".join(lines))
        lines.append(line)
    assert _jit_dirs(child.pid), "the tune made no JIT folder"
    child.send_signal(sig)
    _, err = child.communicate(timeout=30)
    assert child.returncode == ExitCode.INTERRUPTED, err
    name = signal.Signals(sig).name
    assert err.decode().splitlines()[-1] == f"cltune tune: interrupted ({name})"
    assert not _jit_dirs(child.pid) and not out.exists()


@pytest.mark.slow
def test_a_stop_signal_during_the_process_pool_stops_its_workers(tmp_path, gains_file):
    """SIGTERM while validate's chunks run in worker processes: the command ends without
    waiting for their tasks, and no worker is left behind. (The tune's high-fidelity check,
    which this test stopped before, is one batch in the command's own process now.)"""
    child = subprocess.Popen(
        [*CLI, "validate", str(gains_file), "--fidelity", "high", "--samples", "400",
         "--workers", "2", "--out", str(tmp_path / "val")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )  # fmt: skip
    while b"tasks done" not in (line := child.stderr.readline()):  # the first chunk back
        assert line, child.wait()
    workers: list[str] = []
    t_end = time.monotonic() + 30
    while not workers and time.monotonic() < t_end:
        ps = subprocess.run(["ps", "-o", "pid=", "--ppid", str(child.pid)], capture_output=True)
        workers = ps.stdout.decode().split()
        time.sleep(0.05)
    assert workers, "no worker processes"
    child.send_signal(signal.SIGTERM)
    assert child.wait(timeout=30) == ExitCode.INTERRUPTED
    err = child.stderr.read().decode()
    assert "cltune validate: interrupted (SIGTERM)" in err.splitlines(), err
    t_end = time.monotonic() + 10
    while any(os.path.exists(f"/proc/{pid}") for pid in workers) and time.monotonic() < t_end:
        time.sleep(0.05)
    assert not [pid for pid in workers if os.path.exists(f"/proc/{pid}")]


def test_jit_folders_of_dead_processes_are_removed(tmp_path):
    from tuner.sim.native import remove_stale_jit_dirs

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    stale = [tmp_path / f"cltune-{k}-{dead.stdout.strip()}-abc" for k in ("jit", "native")]
    live = tmp_path / f"cltune-jit-{os.getpid()}-abc"
    old = tmp_path / "cltune-jit-abc"  # no pid in the name: not ours to judge
    for folder in (*stale, live, old):
        folder.mkdir()
        (folder / "f.c").write_text("int f;")
    assert sorted(remove_stale_jit_dirs(str(tmp_path))) == sorted(map(str, stale))
    assert not any(p.exists() for p in stale) and live.exists() and old.exists()


def test_simulate_refuses_a_link_before_any_work(cli, tmp_path):
    other = tmp_path / "sim"
    other.mkdir()
    (tmp_path / "victim").write_text("keep me")
    (other / "response.png").symlink_to(tmp_path / "victim")
    code, _, err = cli(["simulate", "--out", str(other), "--duration", "1"])
    assert code == 2 and "--out: " in err and "is a symbolic link" in _error_line(err)
    assert (tmp_path / "victim").read_text() == "keep me"
    assert [p.name for p in other.iterdir()] == ["response.png"]


@pytest.mark.slow
def test_simulate_keeps_a_rig_folders_metrics(cli, tmp_path):
    out = tmp_path / "rig"
    out.mkdir()
    (out / "log.csv").write_text("rig log")
    (out / "metrics.json").write_text("rig metrics")
    code, stdout, err = cli(["simulate", "--out", str(out), "--duration", "1"])
    assert code == 0, err
    assert (out / "metrics.json").read_text() == "rig metrics"
    assert (out / "metrics.new.json").exists() and "log.csv exists and is kept" in stdout
