"""Tests of the rig runner (tuner/hardware/: runner, loop, log, report, prediction) and of
``cltune rig``.

End to end on the simulated rig (log, metrics, figure; the runner + SimulatedRig reproduce
tuner.sim.hifi_loop.simulate_high_fidelity, and the runner's law is
tuner.control.sampled_law.SampledController),
and every exit path on the simulated rig or on the Quanser backend over the fake HIL of
tests/test_rig.py: each safety limit, the missed-deadline budget, faults on read and on write,
a KeyboardInterrupt from the board and a SIGTERM. Each must end with 0 V written (the log's
last row), the board closed, the right exit code and a complete log. A step that does not
settle (hold rule of tuner.sim.metrics) or ends in a limit cycle exits 6, never "completed"; the
prediction is the sampled 3-mode loop; gains files without a passed validation are refused.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _cli import run_cli as _cli
from test_rig import FakeHIL, FakeHILError, fake_factory

from plant.errors import ConfigError
from plant.hifi_sim import HifiSpec
from plant.parameters import FlexibleLinkParams
from plant.rig import Measurement, QuanserRig, RigError, SimulatedRig
from tuner.cli._common import RIG_EXIT, ExitCode
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import load_gains_file, write_gains_file
from tuner.control.sampled_law import SampledController
from tuner.hardware.experiment import RunSpec
from tuner.hardware.log import LOG_COLUMNS, LOG_FORMAT, read_log
from tuner.hardware.prediction import predict
from tuner.hardware.report import STATUSES, plot_compare, step_verdict
from tuner.hardware.runner import run_rig
from tuner.sim.hifi_loop import simulate_high_fidelity
from tuner.sim.metrics import step_metrics
from tuner.sim.sampled_loop import LoopModel, discretise, nominal_scenario, simulate_sampled

TABLE1 = FlexibleLinkParams()
# Stable on the sampled 3-mode loop (spectral radius 0.9978 at 1 kHz, checked below): settles
# at 1.40 s with 4 % overshoot and a 2.2 deg peak tip deflection on the simulated rig.
GOOD = CLGains(a1=108.0, a2=-75.33, a3=104.08, epsilon=0.3463, c0=0.9606)
# K = [14.03, -1.466, 1.510, 0.0564]: unstable on the sampled 3-mode loop (spectral radius
# 1.009); on the simulated rig it ends in a saturated oscillation of the second link mode.
UNSTABLE = CLGains(a1=92.32, a2=-70.30, a3=135.29, epsilon=0.2629, c0=2.853)
PASSED = {"verdict": "pass", "model": "test"}
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def gains_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("gains") / "gains.json"
    write_gains_file(path, GOOD, TABLE1, validation=PASSED)
    return path


@pytest.fixture(scope="module")
def paper_gains_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("gains") / "paper.json"
    write_gains_file(path, CLGains(), TABLE1, validation=PASSED)
    return path


@pytest.fixture(scope="module")
def unstable_gains_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("gains") / "unstable.json"
    write_gains_file(path, UNSTABLE, TABLE1, validation=PASSED)
    return path


def test_fixture_gains_are_what_the_tests_assume():
    plants = discretise([nominal_scenario(TABLE1)], LoopModel())
    from tuner.sim.sampled_loop import spectral_radius

    assert spectral_radius(cl_law(GOOD, TABLE1).K, plants)[0] < 0.999
    K = cl_law(UNSTABLE, TABLE1).K
    np.testing.assert_allclose(K, [14.04, -1.466, 1.510, 0.0565], rtol=2e-3)
    assert spectral_radius(K, plants)[0] > 1.005


def _rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    lines = path.read_text().splitlines()
    meta = [ln for ln in lines if ln.startswith("#")]
    body = [ln for ln in lines if not ln.startswith("#")]
    return meta, list(csv.DictReader(body))


def _assert_stopped_at_zero(out: Path) -> list[dict[str, str]]:
    """The log is complete and its last row is the final 0 V write."""
    meta, rows = _rows(out / "log.csv")
    assert meta[0] == f"# {LOG_FORMAT}"
    last = rows[-1]
    assert last["phase"] == "stop"
    assert float(last["V_applied"]) == 0.0 and float(last["V_cmd"]) == 0.0
    assert all(r["phase"] != "stop" for r in rows[:-1])
    assert float(last["t"]) >= float(rows[-2]["t"]) if len(rows) > 1 else True
    assert any(m.startswith("# status: ") for m in meta)  # the footer: the record is whole
    assert not read_log(out / "log.csv").truncated
    return rows


# --- end to end -------------------------------------------------------------------------------


@pytest.mark.slow
def test_simulated_rig_end_to_end(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    spec = RunSpec(duration=2.0)
    rig = SimulatedRig(loaded.params)
    result = run_rig(rig, loaded, spec, tmp_path)
    assert result.status == "completed"
    assert rig.applied_voltage == 0.0
    rows = _assert_stopped_at_zero(tmp_path)
    assert list(rows[0]) == list(LOG_COLUMNS)
    ctrl = rows[:-1]
    assert len(ctrl) == spec.n_samples == 2001
    t = np.array([float(r["t"]) for r in ctrl])
    np.testing.assert_allclose(np.diff(t), 1e-3, rtol=1e-9)
    assert float(rows[-1]["t"]) == pytest.approx(2.001)  # the 0 V write, one period later
    # Metadata: gains, K, parameters, rate and limits.
    meta = {
        ln[2:].split(":", 1)[0]: json.loads(ln.split(":", 1)[1])
        for ln in (tmp_path / "log.csv").read_text().splitlines()[1:]
        if ln.startswith("#")
    }
    assert meta["gains"] == GOOD.to_dict()
    np.testing.assert_allclose(meta["K"], loaded.K)
    assert meta["nominal_parameters"] == TABLE1.to_dict()
    assert meta["run"]["rate_hz"] == 1000.0 and meta["run"]["alpha_limit_deg"] == 20.0
    assert meta["status"]["status"] == "completed"
    # metrics.json is step_metrics of the logged columns, next to the design-model prediction.
    col = {k: np.array([float(r[k]) for r in ctrl]) for k in ("t", "theta", "alpha", "V_cmd")}
    expected = step_metrics(
        col["t"],
        col["theta"] + col["alpha"],
        math.radians(50),
        alpha=col["alpha"],
        v_cmd=col["V_cmd"],
        v_max=4.2,
    ).to_dict()
    report = json.loads((tmp_path / "metrics.json").read_text())
    assert report["metrics"] == pytest.approx(expected)
    assert math.isfinite(expected["settling_time_s"])  # settles at 1.4 s, held 0.6 s
    # The prediction is the sampled 3-mode loop on the nominal scenario at the run's rate.
    plants = discretise([nominal_scenario(TABLE1)], LoopModel(rate_hz=1000.0))
    rec = simulate_sampled(loaded.K, plants, theta_d=math.radians(50), duration=2.0, v_max=4.2)
    # ... of what the log records: alpha (and so the tip angle) as the gauge reads it
    gauge = step_metrics(
        rec.t,
        rec.theta[0] + rec.alpha_meas[0],
        math.radians(50),
        alpha=rec.alpha_meas[0],
        v_cmd=rec.v_cmd[0],
        v_max=4.2,
    ).to_dict()
    pred = dict(zip(expected, gauge.values(), strict=True))
    assert report["predicted_sampled_loop"] == pytest.approx(pred)
    # the simulated rig's gauge (quantised, noisy) reads what the model predicts it reads
    assert report["metrics"]["peak_tip_deflection_deg"] == pytest.approx(
        pred["peak_tip_deflection_deg"], rel=0.02
    )
    assert "sampled 3-mode loop" in report["prediction_model"]
    assert report["metrics"]["settling_time_s"] == pytest.approx(pred["settling_time_s"], abs=0.05)
    assert report["status"] == "completed" and "settled at t = 1.4" in report["message"]
    tm = report["timing"]
    assert tm["deadline_misses"] == 0 and tm["samples"] == 2001
    assert tm["pacing"] == "simulated time" and tm["loop_time_mean_ms"] > 0
    assert (tmp_path / "compare.png").read_bytes()[:8] == PNG
    assert "loop timing" in result.summary()


@pytest.mark.slow
def test_runner_reproduces_simulate_high_fidelity(gains_file, tmp_path):
    """Runner + SimulatedRig in simulated time == the sampled-data simulation, same seed."""
    loaded = load_gains_file(gains_file)
    hifi = HifiSpec(seed=11)
    run_rig(SimulatedRig(loaded.params, spec=hifi), loaded, RunSpec(duration=1.0), tmp_path)
    log = read_log(tmp_path / "log.csv")
    ref = simulate_high_fidelity(
        loaded.K,
        hifi.plant_params(loaded.params),
        theta_d=math.radians(50),
        duration=1.0,
        spec=hifi,
    )
    np.testing.assert_allclose(log.column("theta"), ref.theta_meas, rtol=0, atol=1e-12)
    np.testing.assert_allclose(log.column("alpha"), ref.alpha_meas, rtol=0, atol=1e-12)
    np.testing.assert_allclose(log.column("V_applied"), ref.v_applied, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(log.column("theta_dot_est"), ref.theta_dot_est, atol=1e-9)


@pytest.mark.slow
def test_pulse_experiment_has_free_segments(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    spec = RunSpec(experiment="pulse", duration=2.5, pulse_V=1.0)
    result = run_rig(SimulatedRig(loaded.params), loaded, spec, tmp_path)
    assert result.status == "completed"
    log = read_log(tmp_path / "log.csv")
    t, v = log.column("t"), log.column("V_applied")
    phase = log.phase[log.control]
    assert set(phase) == {"rest", "pulse", "free"}
    assert np.all(v[phase != "pulse"] == 0.0)
    # doublets: +1 V then -1 V, the next one mirrored
    np.testing.assert_allclose(t, np.arange(t.size) * 1e-3, atol=1e-12)
    assert v[200:300].tolist() == [1.0] * 100  # t = 0.2 .. 0.299 s
    assert v[300:400].tolist() == [-1.0] * 100
    assert v[1200:1300].tolist() == [-1.0] * 100
    assert v[1300:1400].tolist() == [1.0] * 100
    assert len(log.segments("free")) == 3
    report = json.loads((tmp_path / "metrics.json").read_text())
    assert "metrics" not in report and "identify" in report["metrics_note"]
    assert (tmp_path / "compare.png").exists()
    _assert_stopped_at_zero(tmp_path)


# --- safety limits -------------------------------------------------------------------------------


@pytest.mark.slow
def test_tip_deflection_limit_trips_and_ends_at_zero_volts(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    rig = SimulatedRig(loaded.params)
    spec = RunSpec(duration=2.0, alpha_limit=math.radians(1.0))  # the step bends the tip ~2.2 deg
    result = run_rig(rig, loaded, spec, tmp_path)
    assert result.status == "limit"
    assert "tip deflection |alpha|" in result.message and "limit 1 deg" in result.message
    assert rig.applied_voltage == 0.0
    rows = _assert_stopped_at_zero(tmp_path)
    stop = rows[-1]
    assert abs(float(stop["alpha"])) > math.radians(1.0)  # the tripping reading
    assert len(rows) < 2001
    assert json.loads((tmp_path / "metrics.json").read_text())["status"] == "limit"


@pytest.mark.slow
def test_hub_angle_limit_trips(paper_gains_file, tmp_path):
    loaded = load_gains_file(paper_gains_file)  # the paper's gains overshoot by ~70 %
    rig = SimulatedRig(loaded.params)
    result = run_rig(rig, loaded, RunSpec(theta_limit=math.radians(60.0)), tmp_path)
    assert result.status == "limit"
    assert "hub angle |theta|" in result.message
    assert rig.applied_voltage == 0.0
    rows = _assert_stopped_at_zero(tmp_path)
    assert abs(float(rows[-1]["theta"])) > math.radians(60.0)


class _SlowRig(SimulatedRig):
    """A real-time simulated rig whose reads take 3 ms: every 1 ms deadline is missed."""

    def read(self) -> Measurement:
        time.sleep(3e-3)
        return super().read()


@pytest.mark.slow
def test_missed_deadline_budget_stops_the_run(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    rig = _SlowRig(loaded.params, real_time=True)
    result = run_rig(rig, loaded, RunSpec(max_deadline_misses=5), tmp_path)
    assert result.status == "deadline"
    assert "missed 6 deadlines (budget 5)" in result.message
    assert result.timing["deadline_misses"] == 6
    assert rig.applied_voltage == 0.0
    _assert_stopped_at_zero(tmp_path)


# --- faults and interrupts on the Quanser backend -----------------------------------------------


# The Quanser backend runs in real time; on a loaded test machine a 1 kHz Python loop misses
# deadlines, which must not turn these fault tests into deadline stops.
RT = RunSpec(duration=1.0, max_deadline_misses=10**6)


def _quanser(**fake) -> tuple[QuanserRig, list[FakeHIL]]:
    factory = fake_factory(**fake)
    return QuanserRig(hil_factory=factory), factory.made


@pytest.mark.parametrize("method", ["task_read"])  # hardware timed: one call reads both
@pytest.mark.slow
def test_read_fault_writes_zero_closes_and_keeps_the_log(gains_file, tmp_path, method):
    loaded = load_gains_file(gains_file)
    rig, made = _quanser(fail={method: 30})
    result = run_rig(rig, loaded, RT, tmp_path)
    assert result.status == "fault"
    assert "quanser: read failed" in result.message and f"{method} failed" in result.message
    card = made[0]
    assert card.closed and card.writes[-1] == 0.0
    rows = _assert_stopped_at_zero(tmp_path)
    assert len(rows) == 29 + 1  # 29 good samples, then the stop row
    assert json.loads((tmp_path / "metrics.json").read_text())["status"] == "fault"


@pytest.mark.slow
def test_write_fault_writes_zero_closes_and_keeps_the_log(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    rig, made = _quanser(fail={"write_analog": 41})  # write 1 is open's 0 V
    result = run_rig(rig, loaded, RT, tmp_path)
    assert result.status == "fault" and "quanser: write failed" in result.message
    assert result.stop_written
    card = made[0]
    assert card.closed and card.writes[-1] == 0.0
    rows = _assert_stopped_at_zero(tmp_path)
    assert len(rows) == 39 + 1


@pytest.mark.slow
def test_a_board_that_refuses_every_write_is_still_closed(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    rig, made = _quanser(fail={"write_analog": "all_after:11"})
    result = run_rig(rig, loaded, RT, tmp_path)
    assert result.status == "fault"
    assert not result.stop_written and "final 0 V write FAILED" in result.message
    assert made[0].closed
    _, rows = _rows(tmp_path / "log.csv")
    assert rows[-1]["phase"] == "stop" and rows[-1]["V_applied"] == "nan"


@pytest.mark.slow
def test_keyboard_interrupt_from_the_board_ends_at_zero_volts(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    rig, made = _quanser(fail={"task_read": 50}, exc=KeyboardInterrupt())
    result = run_rig(rig, loaded, RT, tmp_path)
    assert result.status == "interrupted"
    assert "Ctrl-C" in result.message
    assert made[0].closed and made[0].writes[-1] == 0.0
    rows = _assert_stopped_at_zero(tmp_path)
    assert len(rows) == 49 + 1


@pytest.mark.slow
def test_interrupt_during_the_zero_volt_write_is_retried(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    # write 21 (a control write) and write 22 (the first stop attempt) raise Ctrl-C
    rig, made = _quanser(fail={"write_analog": (21, 22)}, exc=KeyboardInterrupt())
    result = run_rig(rig, loaded, RT, tmp_path)
    assert result.status == "interrupted" and result.stop_written
    assert made[0].writes[-1] == 0.0 and made[0].closed
    _assert_stopped_at_zero(tmp_path)


class _TerminatedRig(SimulatedRig):
    """Sends this process SIGTERM from inside the loop (like `kill PID` during a run)."""

    def read(self) -> Measurement:
        m = super().read()
        if m.t >= 0.1 and not getattr(self, "_sent", False):
            self._sent = True
            os.kill(os.getpid(), signal.SIGTERM)  # the handler runs in this (main) thread
        return m


@pytest.mark.slow
def test_sigterm_ends_at_zero_volts_and_restores_the_handler(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    before = signal.getsignal(signal.SIGTERM)
    rig = _TerminatedRig(loaded.params)
    result = run_rig(rig, loaded, RunSpec(duration=2.0), tmp_path)
    assert result.status == "interrupted"
    # The handler only records the signal: the iteration that read t = 0.1 s completes, and
    # the loop stops at the next tick, before reading again.
    assert "SIGTERM" in result.message and "t = 0.100 s" in result.message  # last reading
    assert signal.getsignal(signal.SIGTERM) is before
    assert rig.applied_voltage == 0.0
    rows = _assert_stopped_at_zero(tmp_path)
    assert len(rows) == 101 + 1  # samples at 0 .. 0.100 s, then the stop row


class _NanRig(SimulatedRig):
    def read(self) -> Measurement:
        m = super().read()
        return Measurement(m.t, m.encoder_counts, math.nan, m.theta, math.nan) if m.t > 0.05 else m


@pytest.mark.slow
def test_non_finite_measurement_is_a_fault(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    rig = _NanRig(loaded.params)
    result = run_rig(rig, loaded, RunSpec(duration=1.0), tmp_path)
    assert result.status == "fault" and "non-finite measurement" in result.message
    assert rig.applied_voltage == 0.0


def test_open_failure_propagates_and_leaves_no_folder(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)

    def no_board(card_type, card_identifier):
        raise FakeHILError("-1015: not found")

    out = tmp_path / "new"
    with pytest.raises(RigError, match="cannot open board"):
        run_rig(QuanserRig(hil_factory=no_board), loaded, RunSpec(), out)
    assert not out.exists()


def test_rig_exit_codes_are_distinct():
    codes = {status: RIG_EXIT[status] for status in STATUSES}
    assert codes["completed"] == 0 and ExitCode.ERROR not in codes.values()
    assert codes["not settled"] == codes["limit cycle"] == 6
    others = [c for s, c in codes.items() if s not in ("not settled", "limit cycle")]
    assert len(set(others)) == len(others) and 6 not in others
    assert (codes["limit"], codes["deadline"], codes["fault"]) == (12, 13, 5)


# --- input checks ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rate_hz": 5.0}, "rate_hz: must be between 10 and 20000 Hz"),
        ({"duration": 0.0}, "duration: must be finite and > 0"),
        ({"duration": 0.001}, "duration: must cover at least 2 samples"),
        ({"experiment": "chirp"}, "experiment: expected one of step, pulse"),
        ({"theta_d": 0.0}, "theta_d: a step experiment needs a non-zero set-point"),
        ({"theta_d": math.radians(120)}, "theta_d: the set-point 120 deg must lie inside"),
        ({"alpha_limit": -1.0}, "alpha_limit: must be finite and > 0"),
        ({"max_deadline_misses": -1}, "max_deadline_misses: expected a whole number >= 0"),
        ({"filter_cutoff": 2 * math.pi * 600}, "Nyquist"),
        ({"pulse_period": 0.3}, "pulse_period: must be >= 2 pulse_width \\+ 0.3 s"),
        ({"pulse_start": -1.0}, "pulse_start: must be finite and >= 0"),
        ({"experiment": "pulse", "duration": 0.5}, "duration: the pulse experiment needs"),
    ],
)
def test_run_spec_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        RunSpec(**kwargs)


def test_pulse_above_the_voltage_limit_is_refused(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    with pytest.raises(ConfigError, match="pulse_V: must not exceed the gains file's"):
        run_rig(SimulatedRig(), loaded, RunSpec(experiment="pulse", pulse_V=5.0), tmp_path)


def test_read_log_errors(tmp_path):
    with pytest.raises(ConfigError, match="log file not found"):
        read_log(tmp_path / "missing.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("t,theta\n0,0\n")
    with pytest.raises(ConfigError, match="not a cltune rig log"):
        read_log(bad)
    bad.write_text(f"# {LOG_FORMAT}\n# run: {{\n")
    with pytest.raises(ConfigError, match="line 2: metadata is not valid JSON"):
        read_log(bad)
    bad.write_text(f"# {LOG_FORMAT}\nt,theta,phase\n")
    with pytest.raises(ConfigError, match="missing column\\(s\\) alpha, V_cmd, V_applied"):
        read_log(bad)
    bad.write_text(f"# {LOG_FORMAT}\nt,theta,alpha,V_cmd,V_applied,phase\n0,x,0,0,0,control\n")
    with pytest.raises(ConfigError, match="line 3: theta = 'x' is not a number"):
        read_log(bad)
    bad.write_text(f"# {LOG_FORMAT}\nt,theta,alpha,V_cmd,V_applied,phase\n0,0,0\n")
    with pytest.raises(ConfigError, match="line 3: expected 6 values, got 3"):
        read_log(bad)


# --- command line --------------------------------------------------------------------------------


@pytest.mark.slow
def test_cli_rig_sim(gains_file, tmp_path, capsys):
    code, out, err = _cli(
        [
            "rig",
            "--backend",
            "sim",
            str(gains_file),
            "--duration",
            "2.5",
            "--out",
            str(tmp_path / "run"),
        ],
        capsys,
    )
    assert code == 0, err
    assert "run completed" in out and "settled at t = 1.4" in out and "loop timing" in out
    for name in ("log.csv", "metrics.json", "compare.png"):
        assert (tmp_path / "run" / name).exists()
    code, out, err = _cli(
        [
            "rig",
            "--backend",
            "sim",
            str(gains_file),
            "--duration",
            "1",
            "--alpha-limit-deg",
            "1",
            "--out",
            str(tmp_path / "trip"),
        ],
        capsys,
    )
    assert code == ExitCode.LIMIT_TRIPPED == 12
    assert err.strip().splitlines()[-1].startswith("cltune rig: limit: tip deflection")


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--rate", "5"], "--rate: must be between 10 and 20000 Hz, got 5"),
        (["--duration", "-1"], "--duration: must be finite and > 0"),
        (["--step-deg", "150"], "--step-deg: the set-point 150 deg must lie inside"),
        (["--filter-hz", "900"], "--filter-hz: must be below the Nyquist"),
        (["--max-misses", "-2"], "--max-misses: expected a whole number >= 0"),
        (["--modes", "0"], "--modes: expected a whole number between 1 and 100"),
        (["--board", "q8_usb"], "--board: applies to --backend quanser only"),
        (["--experiment", "pulse", "--pulse-volts", "9"], "--pulse-volts: must not exceed"),
        (["--sim-params", "/nonexistent.toml"], "parameters file not found"),
    ],
)
def test_cli_rig_bad_input_is_one_line(gains_file, tmp_path, capsys, extra, match):
    code, _, err = _cli(
        [
            "rig",
            "--backend",
            "sim",
            str(gains_file),
            "--out",
            str(tmp_path / "x"),
            *extra,
        ],
        capsys,
    )
    assert code == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and match.replace("\\", "") in lines[0], err
    assert not (tmp_path / "x").exists()


def test_cli_rig_quanser_without_package_and_sim_only_flags(
    gains_file, tmp_path, capsys, monkeypatch
):
    monkeypatch.setitem(sys.modules, "quanser", None)
    monkeypatch.setitem(sys.modules, "quanser.hardware", None)
    base = ["rig", "--backend", "quanser", str(gains_file), "--out", str(tmp_path / "q")]
    code, _, err = _cli(base, capsys)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "not on PyPI" in err
    assert not (tmp_path / "q").exists()
    code, _, err = _cli([*base, "--real-time"], capsys)
    assert code == 2 and "--real-time: applies to --backend sim only" in err
    code, _, err = _cli(["rig", "--backend", "sim", str(tmp_path / "none.json")], capsys)
    assert code == 2 and "gains file not found" in err


# --- one sampled law ------------------------------------------------------------------------------


@pytest.mark.slow
def test_runner_law_is_the_sampled_controller(gains_file, tmp_path):
    """Replaying the logged angles through tuner.control.sampled_law.SampledController gives
    the logged velocity estimates and voltages bit for bit (the runner has no law of its own)."""
    loaded = load_gains_file(gains_file)
    spec = RunSpec(duration=0.5, rate_hz=500.0, filter_cutoff=2 * math.pi * 30.0)
    run_rig(SimulatedRig(loaded.params, spec=HifiSpec(rate_hz=500.0)), loaded, spec, tmp_path)
    log = read_log(tmp_path / "log.csv")
    ctrl = SampledController(
        loaded.K,
        theta_d=spec.theta_d,
        v_max=loaded.voltage_limit_V,
        dt=spec.period,
        cutoff=spec.filter_cutoff,
        damping=spec.filter_damping,
    )
    for i, (th, al) in enumerate(zip(log.column("theta"), log.column("alpha"), strict=True)):
        thd, ald = ctrl.velocities(th, al)
        v_cmd, v_app = ctrl.command(th, al, thd, ald)
        assert (thd, ald) == (log.column("theta_dot_est")[i], log.column("alpha_dot_est")[i])
        assert (v_cmd, v_app) == (log.column("V_cmd")[i], log.column("V_applied")[i])


def test_sampled_controller_clamp_and_errors():
    ctrl = SampledController(
        [1.0, 2.0, 0.0, 0.0], theta_d=1.0, v_max=4.2, dt=1e-3, cutoff=300.0, damping=0.9
    )
    assert ctrl.clamp(9.0) == 4.2 and ctrl.clamp(-9.0) == -4.2 and ctrl.clamp(1.5) == 1.5
    assert ctrl.command(0.0, 0.0, 0.0, 0.0) == (-2.0, -2.0)
    assert ctrl.command(0.0, -3.0, 0.0, 0.0) == (-5.0, -4.2)  # (theta, alpha, ...)
    kwargs = {"theta_d": 1.0, "v_max": 4.2, "dt": 1e-3, "cutoff": 300.0, "damping": 0.9}
    with pytest.raises(ConfigError, match=r"^K: expected 4 finite numbers"):
        SampledController([1.0, 2.0, 3.0], **kwargs)
    with pytest.raises(ConfigError, match=r"^K: expected 4 finite numbers"):
        SampledController([1.0, math.nan, 0.0, 0.0], **kwargs)
    with pytest.raises(ConfigError, match=r"^v_max: must be finite and > 0"):
        SampledController([1.0, 2.0, 0.0, 0.0], **{**kwargs, "v_max": 0.0})
    with pytest.raises(ConfigError, match=r"^theta_d: must be finite"):
        SampledController([1.0, 2.0, 0.0, 0.0], **{**kwargs, "theta_d": math.inf})
    with pytest.raises(ConfigError, match=r"^filter cutoff: must be below the Nyquist"):
        SampledController([1.0, 2.0, 0.0, 0.0], **{**kwargs, "cutoff": 4000.0})


# --- the prediction: the sampled 3-mode loop --------------------------------------------------


@pytest.mark.slow
def test_prediction_is_the_sampled_loop_at_the_run_rate_and_filters(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    spec = RunSpec(
        duration=2.2, rate_hz=500.0, filter_cutoff=2 * math.pi * 40.0, filter_damping=0.8
    )
    run_rig(SimulatedRig(loaded.params, spec=HifiSpec(rate_hz=500.0)), loaded, spec, tmp_path)
    log = read_log(tmp_path / "log.csv")
    pred = predict(log, loaded)
    loop = LoopModel(rate_hz=500.0, filter_cutoff_hz=40.0, filter_damping=0.8)
    rec = simulate_sampled(
        loaded.K,
        discretise([nominal_scenario(loaded.params)], loop),
        theta_d=spec.theta_d,
        duration=2.2,
        v_max=4.2,
    )
    np.testing.assert_array_equal(pred.t, rec.t)
    # alpha as the gauge reads it (what the log records), on the true hub angle
    np.testing.assert_allclose(pred.alpha, rec.alpha_meas[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(pred.theta, rec.theta[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(pred.tip, rec.theta[0] + rec.alpha_meas[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(pred.v_cmd, rec.v_cmd[0], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(pred.v_applied, np.clip(rec.v_cmd[0], -4.2, 4.2))
    assert pred.model == loop.label
    # Without the gains file the log header gives the same prediction.
    again = predict(log)
    np.testing.assert_array_equal(again.tip, pred.tip)
    # The measured record and the prediction agree (same loop, realistic sensors).
    measured = step_metrics(
        log.column("t"),
        log.column("theta") + log.column("alpha"),
        spec.theta_d,
        alpha=log.column("alpha"),
        v_cmd=log.column("V_cmd"),
        v_max=4.2,
    )
    assert measured.settling_time_s == pytest.approx(pred.metrics().settling_time_s, abs=0.05)
    # compare.png labels it as the sampled 3-mode loop prediction.
    import matplotlib.pyplot as plt

    fig = plot_compare(log, pred)
    labels = [t.get_text() for ax in fig.axes for t in ax.get_legend().get_texts()]
    # each panel's legend sits right of the panels, over no data (issue 11)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    for leg in (ax.get_legend() for ax in fig.axes):
        box = leg.get_window_extent(renderer)
        assert not any(box.overlaps(ax.get_window_extent(renderer)) for ax in fig.axes)
    plt.close(fig)
    assert "tip, sampled 3-mode loop prediction" in labels
    assert "sampled 3-mode loop prediction" in labels
    assert not any("design model" in lb for lb in labels)


# --- the verdict ----------------------------------------------------------------------------------


def _verdict(t, tip, v_cmd, **kwargs):
    return step_verdict(t, tip, 1.0, alpha=np.zeros_like(t), v_cmd=v_cmd, v_max=4.2, **kwargs)


T4 = np.arange(4001) * 1e-3


def test_verdict_settled_when_held():
    tip = 1.0 - np.exp(-T4 / 0.3)  # enters the 2 % band for good at 0.3 ln 50 = 1.17 s
    status, reason = _verdict(T4, tip, np.zeros_like(T4))
    assert status == "completed" and reason.startswith("settled at t = 1.17")


def test_verdict_not_settled_when_inside_only_at_the_end():
    # A slow oscillation that ends inside the band by chance: the old "last exit" rule gave
    # a settling time of ~4 s; the hold rule says not settled.
    tip = 1.0 + 0.1 * np.sin(2 * math.pi * 2.0 * T4)
    status, reason = _verdict(T4, tip, np.zeros_like(T4))
    assert status == "not settled"
    assert "did not stay inside the 2 % band for 0.5 s" in reason
    # The same oscillation with the voltage saturated where |sin| > 0.6, i.e.
    # 1 - 2 asin(0.6) / pi = 59 % of the time: a limit cycle.
    v = np.where(
        np.sin(2 * math.pi * 2.0 * T4) > 0.6,
        5.0,
        np.where(np.sin(2 * math.pi * 2.0 * T4) < -0.6, -5.0, 0.0),
    )
    status, reason = _verdict(T4, tip, v)
    assert 1 - 2 * math.asin(0.6) / math.pi == pytest.approx(0.59, abs=0.001)
    assert status == "limit cycle" and "saturated 59% of the time" in reason


def test_verdict_saturation_without_oscillation_is_not_a_limit_cycle():
    tip = 0.5 + 0.1 * T4  # creeping towards the set-point, saturated, no oscillation
    status, _ = _verdict(T4, tip, np.full_like(T4, 5.0))
    assert status == "not settled"


def test_verdict_oscillation_saturated_at_most_10_percent_is_not_a_limit_cycle():
    tip = 1.0 + 0.1 * np.sin(2 * math.pi * 2.0 * T4)
    v = np.zeros_like(T4)
    v[-100:] = 5.0  # exactly 10 % of the last second (1001 samples): not more than 10 %
    assert _verdict(T4, tip, v)[0] == "not settled"
    v[-120:] = 5.0
    assert _verdict(T4, tip, v)[0] == "limit cycle"


def test_verdict_short_record_inside_the_band():
    t = np.arange(301) * 1e-3
    status, reason = _verdict(t, np.ones_like(t), np.zeros_like(t))
    assert status == "not settled" and "shorter than the 0.5 s hold" in reason


def test_verdict_errors():
    with pytest.raises(ConfigError, match=r"^settle_hold_s: must be finite and >= 0"):
        _verdict(T4, np.ones_like(T4), np.zeros_like(T4), settle_hold_s=-1.0)
    with pytest.raises(ConfigError, match=r"^theta_d: must be a finite non-zero step"):
        step_verdict(T4, np.ones_like(T4), 0.0, alpha=T4, v_cmd=T4, v_max=4.2)


@pytest.mark.slow
def test_short_step_run_is_not_settled_and_exits_6(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    result = run_rig(SimulatedRig(loaded.params), loaded, RunSpec(duration=1.0), tmp_path)
    assert result.status == "not settled"
    assert result.message.startswith("ran the full 1 s, but the tip did not stay inside")
    assert result.summary(6).startswith("run not settled (exit 6): ")
    assert result.summary().startswith("run not settled: ")
    assert result.metrics["settling_time_s"] == math.inf
    report = json.loads((tmp_path / "metrics.json").read_text())
    assert (report["status"], report["record_elsewhere"]) == ("not settled", False)
    assert read_log(tmp_path / "log.csv").header["status"]["status"] == "not settled"
    _assert_stopped_at_zero(tmp_path)


@pytest.mark.slow
def test_pulse_run_gets_no_verdict(gains_file, tmp_path):
    loaded = load_gains_file(gains_file)
    spec = RunSpec(experiment="pulse", duration=1.0, pulse_V=1.0)
    result = run_rig(SimulatedRig(loaded.params), loaded, spec, tmp_path)
    assert result.status == "completed"


# --- the command line: verdicts and refused gains -----------------------------------------------


def _rig_cli(gains: Path, out: Path, capsys, *extra: str) -> tuple[int, str, str]:
    return _cli(["rig", str(gains), "--backend", "sim", "--out", str(out), *extra], capsys)


@pytest.mark.slow
def test_cli_rig_unstable_gains_end_in_a_limit_cycle_and_exit_6(
    unstable_gains_file, tmp_path, capsys
):
    code, out, err = _rig_cli(unstable_gains_file, tmp_path / "u", capsys)
    assert code == ExitCode.NOT_SETTLED == 6, err
    verdict = out.splitlines()[0]
    assert verdict.startswith("run ended in a limit cycle (exit 6): ran the full 4 s, but")
    assert "completed" not in verdict
    assert err.strip().splitlines()[-1].startswith("cltune rig: limit cycle: ")
    report = json.loads((tmp_path / "u" / "metrics.json").read_text())
    assert report["status"] == "limit cycle" and report["metrics"]["settling_time_s"] == "inf"
    # The sampled loop predicted it: the prediction does not settle either.
    assert report["predicted_sampled_loop"]["settling_time_s"] == "inf"


@pytest.mark.slow
def test_cli_rig_short_run_says_not_settled(gains_file, tmp_path, capsys):
    code, out, err = _rig_cli(gains_file, tmp_path / "s", capsys, "--duration", "1")
    assert code == 6, err
    assert out.splitlines()[0].startswith("run not settled (exit 6): ")
    assert "cltune rig: not settled: " in err


@pytest.mark.parametrize(
    ("validation", "match"),
    [
        (None, "refused: the file records no validation on the loop that runs"),
        (
            {"verdict": "fail", "model": "sampled 3-mode loop", "reason": "rho 1.009"},
            "refused: its recorded validation failed on the sampled 3-mode loop: rho 1.009",
        ),
    ],
    ids=["missing", "failed"],
)
@pytest.mark.slow
def test_cli_rig_refuses_unvalidated_gains_unless_accepted(tmp_path, capsys, validation, match):
    gains = tmp_path / "gains.json"
    write_gains_file(gains, GOOD, TABLE1, validation=validation)
    code, out, err = _rig_cli(gains, tmp_path / "x", capsys, "--duration", "2.5")
    assert code == 2 and out == ""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and match in lines[0], err
    assert "--accept-unvalidated" in lines[0]
    assert not (tmp_path / "x").exists()
    code, out, err = _rig_cli(
        gains, tmp_path / "y", capsys, "--duration", "2.5", "--accept-unvalidated"
    )
    assert code == 0, err
    assert out.startswith("run completed (exit 0): ")


def test_cli_rig_help_documents_the_exit_codes(capsys):
    code, out, _ = _cli(["rig", "--help"], capsys)
    assert code == 0
    text = " ".join(out.split())
    for words in (
        "0 completed",
        "2 bad input",
        "5 rig fault",
        "6 step not settled or limit cycle",
        "12 a safety limit tripped",
        "13 missed-deadline budget exceeded",
        "130 interrupted",
        "--accept-unvalidated",
    ):
        assert words in text, words


@pytest.mark.slow
def test_quanser_run_is_hardware_timed_with_the_watchdog_armed(gains_file, tmp_path):
    """On the Quanser backend the loop samples on the board's clock (time stamps exactly
    k / rate) and the watchdog is armed before the first write and reloaded by every one."""
    loaded = load_gains_file(gains_file)
    rig, made = _quanser()
    spec = RunSpec(duration=0.5, max_deadline_misses=10**6)
    result = run_rig(rig, loaded, spec, tmp_path)
    assert result.stop_written
    names = [name for name, _ in made[0].calls]
    first_write = names.index("write_analog", names.index("task_start"))
    assert names.index("watchdog_start") < first_write
    assert names.count("watchdog_reload") >= result.samples  # every control write reloads
    assert names[-6:] == [  # QuanserRig.close: 0 V, end the task and the watchdog, 0 V
        "write_analog",
        "task_stop",
        "task_delete",
        "watchdog_stop",
        "watchdog_clear",
        "write_analog",
    ]
    assert made[0].closed and made[0].writes[-2:] == [0.0, 0.0]
    rlog = read_log(tmp_path / "log.csv")
    assert rlog.header["rig"]["hardware_timed"] is True
    assert rlog.header["rig"]["watchdog_timeout_s"] == spec.watchdog_timeout
    k = rlog.column("t") / spec.period
    np.testing.assert_allclose(k, np.round(k), atol=1e-9)  # on the board's sample grid
    missed = rlog.column("missed_ticks")
    assert round(k[-1]) == rlog.n_control - 1 + missed.sum()  # every sample used or counted
