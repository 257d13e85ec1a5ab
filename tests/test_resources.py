"""Resource exhaustion and special files: sizes the machine cannot hold are refused up front,
user files are read only when they are regular files of bounded size, and RK4 steps outside
the integrator's stability region are refused (issue 10, section 4)."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from _cli import run_cli
from _shared import TABLE1
from hypothesis import given, settings
from hypothesis import strategies as st

import plant.resources as resources
from plant._io import read_text, read_toml
from plant.errors import ConfigError, GainsFileError
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law

GiB = 2**30
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def machine(monkeypatch: pytest.MonkeyPatch):
    """``machine(n_bytes)``: make :func:`available_memory_bytes` report ``n_bytes``."""

    def set_available(n_bytes: float) -> None:
        monkeypatch.setattr(resources, "available_memory_bytes", lambda: int(n_bytes))

    return set_available


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# --------------------------------------------------------------------------- plant.resources
def test_available_memory_takes_the_lower_of_meminfo_and_the_cgroup(tmp_path, monkeypatch):
    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemTotal:       32000000 kB\nMemAvailable:   10485760 kB\n")
    limit, current = tmp_path / "memory.max", tmp_path / "memory.current"
    limit.write_text(f"{4 * GiB}\n")
    current.write_text(f"{1 * GiB}\n")
    monkeypatch.setattr(resources, "MEMINFO", meminfo)
    monkeypatch.setattr(resources, "CGROUP_MEMORY_MAX", limit)
    monkeypatch.setattr(resources, "CGROUP_MEMORY_CURRENT", current)
    assert resources.available_memory_bytes() == 3 * GiB  # 4 GiB limit, 1 GiB used
    limit.write_text("max\n")  # no cgroup limit: MemAvailable (10485760 KiB = 10 GiB)
    assert resources.available_memory_bytes() == 10 * GiB
    limit.write_text(f"{64 * GiB}\n")  # a limit above MemAvailable does not raise it
    assert resources.available_memory_bytes() == 10 * GiB


def test_available_memory_falls_back_to_sysconf(tmp_path, monkeypatch):
    for name in ("MEMINFO", "CGROUP_MEMORY_MAX", "CGROUP_MEMORY_CURRENT"):
        monkeypatch.setattr(resources, name, tmp_path / "absent")
    pages = {"SC_AVPHYS_PAGES": 1000, "SC_PAGE_SIZE": 4096}
    monkeypatch.setattr(resources.os, "sysconf", lambda name: pages[name])
    assert resources.available_memory_bytes() == 4096 * 1000


def test_available_memory_of_this_machine_is_plausible():
    assert 16 * 2**20 < resources.available_memory_bytes() < 2**50


def test_require_memory_refuses_in_one_line(machine):
    machine(21.3 * GiB)
    with pytest.raises(ConfigError) as info:
        resources.require_memory("samples", 67.1 * GiB, "1000000000 Monte Carlo samples")
    assert str(info.value) == (
        "samples: needs about 67.1 GiB for 1000000000 Monte Carlo samples, "
        "but only 21.3 GiB is available"
    )
    resources.require_memory("samples", 0.79 * 21.3 * GiB, "x")  # below the 80 % share
    with pytest.raises(ConfigError, match=r"samples: needs about 17\.3 GiB"):
        resources.require_memory("samples", 0.81 * 21.3 * GiB, "x")


@pytest.mark.parametrize("n_bytes", [math.inf, math.nan])
def test_require_memory_refuses_a_non_finite_estimate(machine, n_bytes):
    machine(64 * GiB)
    with pytest.raises(ConfigError, match=r"^dt: needs about (inf|nan) bytes for x"):
        resources.require_memory("dt", n_bytes, "x")


# --------------------------------------------------------------------------- sizes, CLI
def test_tune_with_a_billion_scenarios_is_refused_up_front(machine, tmp_path, capsys):
    machine(16 * GiB)
    out = tmp_path / "out"
    code, _, err = run_cli(["tune", "--scenarios", "1000000000", "--out", str(out)], capsys)
    line = _one_line(err)
    assert code == 2
    assert "tune.scenarios: needs about" in line and "PiB" in line
    assert "16 GiB is available" in line
    assert not out.exists()


def test_the_default_tune_fits_a_small_machine(machine):
    from tuner.tuning.config import load_tune_config

    machine(1 * GiB)  # 32 scenarios x 2 steps x 4001 samples x 256 B = 66 MB
    assert load_tune_config().scenarios == 32
    machine(60 * 2**20)  # below that, the same study is refused
    with pytest.raises(ConfigError, match=r"^tune\.scenarios: needs about 62\.5 MiB for 32 "):
        load_tune_config()


def test_validate_with_a_billion_samples_is_refused_up_front(machine, tmp_path, capsys):
    machine(21.3 * GiB)
    gains = tmp_path / "g.json"
    from tuner.control.gains_file import write_gains_file

    write_gains_file(gains, CLGains(), TABLE1)
    out = tmp_path / "out"
    argv = ["validate", str(gains), "--samples", "1000000000", "--out", str(out)]
    code, _, err = run_cli(argv, capsys)
    assert code == 2
    assert _one_line(err).endswith(
        "--samples: needs about 954 GiB for 1000000000 Monte Carlo samples x 1 controller(s), "
        "but only 21.3 GiB is available"
    )
    assert not out.exists()


def test_the_default_validation_fits_a_small_machine(machine):
    from tuner.analysis.montecarlo import DEFAULT_SAMPLES, MONTE_CARLO_BYTES_PER_SAMPLE

    machine(64 * 2**20)
    resources.require_memory("samples", DEFAULT_SAMPLES * 4 * MONTE_CARLO_BYTES_PER_SAMPLE, "x")


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (["--duration", "1e7"], r"--duration: needs about 29\.1 TiB for 1e\+10 RK4 steps"),
        (["--dt", "1e-9"], r"--dt: needs about 11\.6 TiB for 4e\+09 RK4 steps"),
    ],
)
def test_simulate_refuses_records_that_cannot_fit(machine, tmp_path, capsys, flags, expected):
    machine(21.3 * GiB)
    out = tmp_path / "out"
    code, _, err = run_cli(["simulate", *flags, "--out", str(out)], capsys)
    assert code == 2
    assert _one_line(err).startswith("cltune simulate: error: ")
    assert re.search(expected, err), err
    assert not out.exists()


def test_the_default_record_fits_a_small_machine(machine):
    from tuner.sim.closed_loop import SimulationSpec, require_simulation_memory

    machine(64 * 2**20)  # 4000 steps x 3.2 kB = 12.8 MB
    require_simulation_memory(SimulationSpec())
    with pytest.raises(ConfigError, match=r"^duration: needs about .* x 100 records"):
        require_simulation_memory(SimulationSpec(), records=100)


def test_the_default_margins_fit_a_small_machine(machine):
    from tuner.analysis.margin_study import require_margin_memory

    machine(1 * GiB)  # 256 samples + 2048 corners x 320 KiB = 720 MiB
    require_margin_memory(256, 2048)
    with pytest.raises(ConfigError, match=r"^samples: needs about 720 MiB for the margins of 256 "):
        machine(512 * 2**20)
        require_margin_memory(256, 2048)


# --------------------------------------------------------------------------- RK4 step size
def _rk4_R(z: complex) -> complex:
    return 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24


def test_rk4_stable_step_matches_the_closed_forms():
    from tuner.sim.closed_loop import RK4_REAL_LIMIT, rk4_stable_step

    # negative real axis: R(-x) = 1 <=> x^3 - 4 x^2 + 12 x - 24 = 0, one real root
    roots = np.roots([1.0, -4.0, 12.0, -24.0])
    real_root = float(roots[np.abs(roots.imag) < 1e-12].real[0])
    assert real_root == pytest.approx(2.7853, abs=1e-4)
    assert RK4_REAL_LIMIT == pytest.approx(real_root, rel=1e-12)
    for pole in (-1.0, -148.7, -1e4):
        assert rk4_stable_step(pole) * abs(pole) == pytest.approx(real_root, rel=1e-9)
    # imaginary axis: |R(iy)|^2 = 1 - y^6/72 + y^8/576 <= 1 <=> y <= sqrt(8)
    assert rk4_stable_step(50j) * 50 == pytest.approx(math.sqrt(8.0), rel=1e-9)
    # growing or standing modes are the loop's, not the step's
    assert rk4_stable_step(2.0) == math.inf and rk4_stable_step(0.0) == math.inf


@settings(max_examples=60, deadline=None)
@given(angle=st.floats(0.5 * math.pi + 1e-3, math.pi), size=st.floats(1e-2, 1e4))
def test_rk4_stable_step_is_the_edge_of_the_region(angle, size):
    from tuner.sim.closed_loop import rk4_stable_step

    pole = size * complex(math.cos(angle), math.sin(angle))
    h = rk4_stable_step(pole)
    # every step up to h keeps |R| <= 1, a step 0.1 % beyond it does not
    for frac in np.linspace(0.01, 1.0, 60):
        assert abs(_rk4_R(pole * h * frac)) <= 1.0 + 1e-9
    assert abs(_rk4_R(pole * h * 1.001)) > 1.0


def test_simulate_refuses_an_unstable_rk4_step(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["simulate", "--dt", "0.02", "--epsilon", "2.6", "--c0", "5", "--out", str(out)]
    code, _, err = run_cli(argv, capsys)
    assert code == 2
    assert _one_line(err) == (
        "cltune simulate: error: --dt: RK4 is unstable at 0.02 s for the pole -148.7 1/s; "
        "use dt <= 0.0187 s"
    )
    assert not out.exists()


def test_simulate_refuses_a_step_of_four_seconds(tmp_path, capsys):
    argv = ["simulate", "--dt", "4", "--epsilon", "2.6", "--c0", "5", "--out", str(tmp_path)]
    code, _, err = run_cli(argv, capsys)
    assert code == 2 and "--dt: RK4 is unstable at 4 s" in _one_line(err)


def test_a_step_just_inside_the_bound_settles_as_one_millisecond():
    from tuner.sim.closed_loop import SimulationSpec, simulate

    p = TABLE1
    law = cl_law(CLGains(epsilon=2.6, c0=5.0), p)
    fine = simulate(law, p, SimulationSpec(dt=1e-3)).metrics().settling_time_s
    coarse = simulate(law, p, SimulationSpec(dt=0.0187)).metrics().settling_time_s
    assert fine == pytest.approx(1.93, abs=0.01)
    assert abs(coarse - fine) <= 0.0187  # within one coarse sample


def test_the_step_check_ignores_a_loop_that_is_unstable_itself():
    from tuner.control.linear_law import LinearLaw
    from tuner.sim.closed_loop import check_rk4_step, closed_loop_poles

    law = LinearLaw(K=np.array([0.0, 5.0, 0.0, 0.0]), name="positive", label="positive")
    assert closed_loop_poles(law).max_real_part > 0
    check_rk4_step(1e-3, law.K, TABLE1.to_vector())


def test_the_step_check_names_the_scenario_of_a_batch():
    from tuner.sim.closed_loop import SimulationSpec, check_rk4_step, simulate_metrics

    p = TABLE1
    fast, slow = cl_law(CLGains(epsilon=2.6, c0=5.0), p).K, cl_law(CLGains(), p).K
    P = np.tile(p.to_vector(), (3, 1))
    K = np.vstack([slow, fast, slow])
    check_rk4_step(0.02, slow, P)  # the paper's gains are slow enough
    with pytest.raises(ConfigError, match=r"^dt: RK4 is unstable at 0\.02 s .*\(scenario 1\)"):
        check_rk4_step(0.02, K, P)
    # more than MAX_RK4_SUBSTEPS (16) sub-steps: refused by the batch evaluators too
    with pytest.raises(ConfigError, match=r"^dt: RK4 is unstable at 0\.4 s .*\(scenario 1\)"):
        simulate_metrics(K, P, SimulationSpec(dt=0.4))


def test_the_batch_evaluators_sub_step_a_row_that_needs_it():
    """At 20 ms the fast pole needs 2 RK4 steps per sample: the row equals the 10 ms record
    taken every other sample (scored by step_metrics), the other rows are untouched."""
    from tuner.sim.closed_loop import SimulationSpec, simulate, simulate_metrics
    from tuner.sim.metrics import METRIC_NAMES, step_metrics

    p = TABLE1
    fast, slow = cl_law(CLGains(epsilon=2.6, c0=5.0), p), cl_law(CLGains(), p)
    spec = SimulationSpec(dt=0.02)
    rows = simulate_metrics(np.vstack([fast.K, slow.K]), np.tile(p.to_vector(), (2, 1)), spec)
    fine = simulate(fast, p, SimulationSpec(dt=0.01))
    ref = step_metrics(
        fine.t[::2],
        fine.tip[::2],
        spec.theta_d,
        alpha=fine.alpha[::2],
        v_cmd=fine.v_cmd[::2],
        v_max=spec.v_max,
    )
    np.testing.assert_allclose(rows[0], [ref.to_dict()[n] for n in METRIC_NAMES], rtol=1e-9)
    assert math.isfinite(rows[0][0])  # settles, where a plain 20 ms RK4 did not
    plain = simulate(slow, p, spec).metrics()
    np.testing.assert_allclose(rows[1], [plain.to_dict()[n] for n in METRIC_NAMES], rtol=1e-9)


# --------------------------------------------------------------------------- special files
def test_read_text_refuses_a_folder_and_a_file_over_the_cap(tmp_path):
    with pytest.raises(ConfigError, match=r"cannot read gains file: expected a regular file, "):
        read_text(tmp_path, "gains file")
    big = tmp_path / "big.json"
    big.write_bytes(b"x" * 101)
    with pytest.raises(ConfigError, match=r"big\.json: log must be at most 100 bytes .*got 101"):
        read_text(big, "log", max_bytes=100)
    assert read_text(big, "log", max_bytes=101) == "x" * 101


def test_read_text_refuses_a_name_with_a_nul(tmp_path):
    with pytest.raises(ConfigError, match=r"'.*a\\x00b': cannot read gains file \(embedded null"):
        read_text(str(tmp_path / "a\x00b"), "gains file")


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc")
def test_read_bytes_stops_at_the_cap_when_stat_understates_the_size():
    # /proc files are regular files of size 0 with content: a file that grew after stat
    from plant._io import read_bytes

    assert os.stat("/proc/self/status").st_size == 0
    with pytest.raises(ConfigError, match=r"status: x must be at most 10 bytes .*more than 10"):
        read_bytes("/proc/self/status", "x", max_bytes=10)


def test_read_text_translates_newlines_as_open_did(tmp_path):
    path = tmp_path / "a.toml"
    path.write_bytes(b"a = 1\r\nb = 2\rc = 3\n")
    assert read_text(path, "config") == "a = 1\nb = 2\nc = 3\n"
    assert read_toml(path, "config") == {"a": 1, "b": 2, "c": 3}


@settings(max_examples=80, deadline=None)
@given(data=st.binary(max_size=64))
def test_non_utf8_is_one_line_naming_the_byte_and_offset(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("bytes") / "config.toml"
    path.write_bytes(data)
    try:
        text = read_text(path, "config file")
    except ConfigError as exc:
        message = str(exc)
        assert "\n" not in message
        byte, offset = message.rsplit("(byte 0x", 1)[1].rstrip(")").split(" at offset ")
        n = int(offset)
        assert message.startswith(f"{path}: config file is not UTF-8 text")
        assert data[n] == int(byte, 16)
        data[:n].decode("utf-8")  # everything before the offset is valid
        with pytest.raises(UnicodeDecodeError):
            data.decode("utf-8")
    else:
        assert text == data.decode("utf-8").replace("\r\n", "\n").replace("\r", "\n")


def test_a_study_config_that_is_not_utf8_is_one_line(tmp_path, capsys):
    folder = tmp_path / "study"
    folder.mkdir()
    data = b'[study]\nkind = "pareto"\n# caf\xe9\n'
    (folder / "config.toml").write_bytes(data)
    offset = data.index(b"\xe9")
    (folder / "README.md").write_text("# x\n")
    code, _, err = run_cli(["study", str(folder), "--out", str(tmp_path / "out")], capsys)
    assert code == 2
    assert _one_line(err).endswith(
        f"{folder / 'config.toml'}: study config is not UTF-8 text (byte 0xe9 at offset {offset})"
    )


def test_a_gains_file_that_is_a_symlink_to_a_device_is_refused(tmp_path):
    from tuner.control.gains_file import load_gains_file

    link = tmp_path / "gains.json"
    link.symlink_to("/dev/null")  # in-process: a device that is harmless if read
    with pytest.raises(GainsFileError, match=r"expected a regular file, got a character device"):
        load_gains_file(link, require_validation=False)


_SPECIAL_FILES_SCRIPT = """
import json, sys
from tuner.cli import main
codes = [main(argv) for argv in json.loads(sys.argv[1])]
print(json.dumps(codes))
"""


def test_fifos_and_dev_zero_are_refused_without_hanging(tmp_path):
    """A FIFO as --gains, --config and the identify log, and a gains file that is a symlink
    to /dev/zero: one line each, exit 2. In a child with a timeout, so that a regression (a
    blocking open, an endless read) fails instead of hanging the suite."""
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    zero = tmp_path / "zero.json"
    zero.symlink_to("/dev/zero")
    out = str(tmp_path / "out")
    runs = [
        ["simulate", str(fifo), "--out", out],
        ["tune", "--config", str(fifo), "--out", out],
        ["identify", str(fifo), "--out", str(tmp_path / "p.toml")],
        ["simulate", str(zero), "--out", out],
    ]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(_SPECIAL_FILES_SCRIPT), json.dumps(runs)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        cwd=tmp_path,
    )
    assert json.loads(child.stdout.strip().splitlines()[-1]) == [2, 2, 2, 2], child.stderr
    lines = child.stderr.strip().splitlines()
    assert len(lines) == 4 and "Traceback" not in child.stderr
    for line in [*lines[:3], lines[3]]:
        assert line.count("cannot read") == 1, line  # said once, not wrapped in itself
    for line in lines[:3]:
        assert f"{fifo}: cannot read" in line and "expected a regular file, got a FIFO" in line
    assert (
        f"{zero}: cannot read gains file: expected a regular file, "
        "got a character device (/dev/zero)" in lines[3]
    )
    assert not Path(out).exists()
