"""The closed loops as python-control systems (tuner.sim.statespace, issue 11).

python-control's own analysis of the StateSpace is compared with cltune's simulations and
metrics of the same loops, computed without the StateSpace: the design loop integrated by
RK4 (:func:`tuner.sim.closed_loop.simulate`), the sampled loop stepped with its clamp
(:func:`tuner.sim.sampled_loop.simulate_sampled`), on steps small enough that the clamp
never acts (checked).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

control = pytest.importorskip("control")

from _shared import GOOD, TABLE1, V_MAX  # noqa: E402

from plant.design_model import linearise  # noqa: E402
from plant.errors import ConfigError  # noqa: E402
from plant.uncertainty import Scenario  # noqa: E402
from tuner.control.baselines import lqr_law  # noqa: E402
from tuner.control.cl_law import cl_law  # noqa: E402
from tuner.control.gains_file import load_gains_file, write_gains_file  # noqa: E402
from tuner.sim.closed_loop import SimulationSpec, closed_loop_poles, simulate  # noqa: E402
from tuner.sim.metrics import step_metrics  # noqa: E402
from tuner.sim.sampled_loop import (  # noqa: E402
    LoopModel,
    discretise,
    discretise_sets,
    nominal_scenario,
    simulate_sampled,
    spectral_radius,
    stability_check,
)
from tuner.sim.statespace import to_statespace  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
# _shared.GOOD is well damped on both loops; the unsaturated response is the one compared here.
SMALL_STEP = math.radians(5.0)
"""Not the paper's 50 deg ``_shared.STEP``: ~0.1 V peak command, far from the 4.2 V clamp."""
DURATION = 6.0  # [s]: settled by ~1.4 s, so both the 0.5 s hold and the final value are met


def _tip_info(sys_: control.StateSpace, T: object = None) -> dict[str, float]:
    """python-control's step_info of the tip output, 2 % band (the same as ours)."""
    return control.step_info(sys_["tip", "theta_d"], T=T, SettlingTimeThreshold=0.02)


# --------------------------------------------------------------------------- the design loop
@pytest.fixture(scope="module")
def design_record():
    spec = SimulationSpec(theta_d=SMALL_STEP, duration=DURATION, dt=1e-3, v_max=V_MAX)
    return simulate(cl_law(GOOD), spec=spec)


def test_design_step_info_agrees_with_our_metrics(design_record) -> None:
    res = design_record
    ours = res.metrics()
    assert ours.saturated_fraction == 0.0 and ours.peak_command_V < 0.1 * V_MAX
    assert 1.0 < ours.settling_time_s < DURATION - 1.0  # settled, and held long after
    assert ours.overshoot_pct > 1.0  # a real overshoot to compare
    sys_ = to_statespace(GOOD)
    assert sys_.dt == 0  # continuous time
    # on our grid: python-control's exact (matrix-exponential) response vs our RK4
    info = _tip_info(sys_, T=res.t)
    assert abs(info["SettlingTime"] - ours.settling_time_s) <= res.spec.dt + 1e-12
    assert info["Overshoot"] == pytest.approx(ours.overshoot_pct, rel=1e-6)
    # on python-control's own grid (its choice of step): within one of its steps
    t_pc = control.step_response(sys_["tip", "theta_d"], T=DURATION).time
    info = _tip_info(sys_, T=DURATION)
    assert abs(info["SettlingTime"] - ours.settling_time_s) <= t_pc[1] - t_pc[0]
    assert info["Overshoot"] == pytest.approx(ours.overshoot_pct, rel=1e-4)


def test_design_outputs_are_our_records_per_radian(design_record) -> None:
    res = design_record
    y = control.step_response(to_statespace(GOOD), T=res.t).outputs[:, 0, :] * SMALL_STEP
    for row, ours in zip(y, (res.tip, res.alpha, res.theta, res.v_cmd), strict=True):
        scale = np.max(np.abs(ours))
        assert np.max(np.abs(row - ours)) <= 1e-6 * scale


def test_design_poles_are_those_of_a_plus_bk() -> None:
    params = TABLE1
    for law in (cl_law(GOOD, params, "keep"), lqr_law()):
        A, B = linearise(params)
        expected = np.sort_complex(np.linalg.eigvals(A + B @ law.K[None, :]))
        got = np.sort_complex(control.poles(to_statespace(law)))
        np.testing.assert_allclose(got, expected, rtol=1e-9)
        np.testing.assert_allclose(got, np.sort_complex(closed_loop_poles(law).poles), rtol=1e-9)
    poles = control.poles(to_statespace(GOOD, friction="keep"))
    expected = np.sort_complex(closed_loop_poles(cl_law(GOOD, params, "keep")).poles)
    np.testing.assert_allclose(np.sort_complex(poles), expected, rtol=1e-9)


def test_dc_gains_follow_from_the_equilibrium() -> None:
    """At rest with V = 0 the spring and the hub torque balance only at alpha = 0 and
    theta = theta_d: tip and theta follow the set-point one to one, alpha and V end at 0."""
    for model in ("design", "sampled"):
        sys_ = to_statespace(GOOD, model=model)
        dc = np.asarray(control.dcgain(sys_)).ravel()
        np.testing.assert_allclose(dc[:4], [1.0, 0.0, 1.0, 0.0], atol=1e-9)


# --------------------------------------------------------------------------- the sampled loop
@pytest.fixture(scope="module")
def sampled_record():
    plants = discretise([nominal_scenario()], LoopModel())
    return simulate_sampled(
        cl_law(GOOD).K, plants, theta_d=SMALL_STEP, duration=DURATION, v_max=V_MAX
    )


def test_sampled_step_info_agrees_with_our_metrics(sampled_record) -> None:
    rec = sampled_record
    ours = step_metrics(
        rec.t, rec.tip[0], SMALL_STEP, alpha=rec.alpha[0], v_cmd=rec.v_cmd[0], v_max=V_MAX
    )
    assert ours.saturated_fraction == 0.0 and ours.peak_command_V < 0.1 * V_MAX
    assert 1.0 < ours.settling_time_s < DURATION - 1.0
    assert ours.overshoot_pct > 1.0
    sys_ = to_statespace(GOOD, model="sampled")
    assert sys_.dt == pytest.approx(1e-3)
    for T in (rec.t, DURATION):  # our grid, or python-control's (the loop's samples)
        info = _tip_info(sys_, T=T)
        assert abs(info["SettlingTime"] - ours.settling_time_s) <= sys_.dt + 1e-12
        assert info["Overshoot"] == pytest.approx(ours.overshoot_pct, rel=1e-6)


def test_sampled_outputs_are_our_records_per_radian(sampled_record) -> None:
    rec = sampled_record
    y = control.step_response(to_statespace(GOOD, model="sampled"), T=rec.t).outputs[:, 0, :]
    ours = (rec.tip, rec.alpha, rec.theta, rec.v_cmd, rec.alpha_meas)
    for row, o in zip(y * SMALL_STEP, ours, strict=True):
        assert np.max(np.abs(row - o[0])) <= 1e-9 * np.max(np.abs(o[0]))


def test_sampled_spectral_radius_is_the_loops() -> None:
    K = cl_law(GOOD).K
    for loop in (LoopModel(), LoopModel(n_modes=2, rate_hz=500.0, delay_samples=1)):
        sys_ = to_statespace(GOOD, model="sampled", loop=loop)
        expected = spectral_radius(K, discretise([nominal_scenario()], loop))[0]
        assert np.max(np.abs(control.poles(sys_))) == pytest.approx(expected, rel=1e-12)
        assert sys_.nstates == 2 * loop.n_modes + 2 + 4 + loop.delay_samples
        assert sys_.dt == pytest.approx(1.0 / loop.rate_hz)


def test_sampled_scenario_sets_the_plant() -> None:
    soft = Scenario(params=TABLE1, modal_damping=0.05, gauge_gain=0.9)
    rho = np.max(np.abs(control.poles(to_statespace(GOOD, model="sampled", scenario=soft))))
    expected = spectral_radius(cl_law(GOOD).K, discretise([soft], LoopModel()))[0]
    assert rho == pytest.approx(expected, rel=1e-12)
    nominal = np.max(np.abs(control.poles(to_statespace(GOOD, model="sampled"))))
    assert rho != pytest.approx(nominal, rel=1e-6)


def test_the_default_loop_is_the_default_studys() -> None:
    from tuner.tuning.config import load_tune_config

    assert load_tune_config().loop == LoopModel()


# --------------------------------------------------------------------------- gains files
def _gains_file(tmp_path: Path, loop: LoopModel, friction: str = "keep") -> Path:
    K = cl_law(GOOD, TABLE1, friction).K
    check = stability_check(K, loop, discretise_sets(loop, {"nominal": [nominal_scenario()]}))
    assert check.passed
    path = tmp_path / "gains.json"
    write_gains_file(path, GOOD, TABLE1, friction=friction, validation=check.record())
    return path


def test_a_gains_file_gives_its_k_friction_and_recorded_loop(tmp_path: Path) -> None:
    loop = LoopModel(n_modes=2, rate_hz=500.0, filter_cutoff_hz=40.0)
    loaded = load_gains_file(_gains_file(tmp_path, loop))
    design = to_statespace(loaded)
    expected = np.sort_complex(closed_loop_poles(cl_law(GOOD, friction="keep")).poles)
    np.testing.assert_allclose(np.sort_complex(control.poles(design)), expected, rtol=1e-9)
    sampled = to_statespace(loaded, model="sampled")
    assert sampled.dt == pytest.approx(1.0 / 500.0)
    assert sampled.nstates == 2 * 2 + 2 + 4
    rho = spectral_radius(loaded.K, discretise([nominal_scenario()], loop))[0]
    assert np.max(np.abs(control.poles(sampled))) == pytest.approx(rho, rel=1e-12)
    assert to_statespace(loaded, friction="keep").nstates == 4  # the file's own: accepted


def test_a_gains_file_without_a_loop_block_uses_the_default_loop(tmp_path: Path) -> None:
    path = tmp_path / "bare.json"
    write_gains_file(path, GOOD, TABLE1)
    loaded = load_gains_file(path, require_validation=False)
    sys_ = to_statespace(loaded, model="sampled")
    assert sys_.dt == pytest.approx(LoopModel().dt)
    assert sys_.nstates == 2 * LoopModel().n_modes + 2 + 4


def test_a_bad_recorded_loop_is_refused_naming_it(tmp_path: Path) -> None:
    loaded = load_gains_file(_gains_file(tmp_path, LoopModel()))
    bad = {**loaded.validation, "loop": {**loaded.validation["loop"], "n_modes": 0}}
    with pytest.raises(ConfigError, match=r"^validation\.loop\.n_modes: "):
        to_statespace(_replace_validation(loaded, bad), model="sampled")
    bad = {**loaded.validation, "loop": {"rate": 1000.0}}
    with pytest.raises(ConfigError, match=r"^validation\.loop: .*rate"):
        to_statespace(_replace_validation(loaded, bad), model="sampled")
    with pytest.raises(ConfigError, match=r"^validation\.loop: expected a table"):
        to_statespace(_replace_validation(loaded, {"loop": [1, 2]}), model="sampled")


def _replace_validation(loaded, validation):
    import dataclasses

    return dataclasses.replace(loaded, validation=validation)


# --------------------------------------------------------------------------- refusals
def test_a_bad_model_is_refused_naming_the_valid_ones() -> None:
    with pytest.raises(ConfigError, match=r"^model: expected one of 'design', 'sampled', got 'x'"):
        to_statespace(GOOD, model="x")


def test_bad_arguments_are_refused_naming_them(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"^gains: expected CLGains, LoadedGains"):
        to_statespace([1.0, 2.0, 3.0, 4.0])
    with pytest.raises(ConfigError, match=r"^params: expected FlexibleLinkParams"):
        to_statespace(GOOD, {"J_hub": 1.0})
    with pytest.raises(ConfigError, match=r"^friction: expected one of"):
        to_statespace(GOOD, friction="cancel")
    with pytest.raises(ConfigError, match=r"^friction: applies to CLGains only"):
        to_statespace(lqr_law(), friction="keep")
    loaded = load_gains_file(_gains_file(tmp_path, LoopModel(), friction="keep"))
    with pytest.raises(ConfigError, match=r"^friction: the gains file's K is for friction 'keep'"):
        to_statespace(loaded, friction="compensate")
    with pytest.raises(ConfigError, match=r"^loop, scenario: apply to model='sampled' only"):
        to_statespace(GOOD, loop=LoopModel())
    with pytest.raises(ConfigError, match=r"^loop: expected a LoopModel"):
        to_statespace(GOOD, model="sampled", loop={"n_modes": 2})
    with pytest.raises(ConfigError, match=r"^scenario: expected a plant.uncertainty.Scenario"):
        to_statespace(GOOD, model="sampled", scenario=TABLE1)


def test_without_python_control_the_error_says_how_to_install_it(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "control", None)  # `import control` raises ImportError
    with pytest.raises(
        ConfigError,
        match=r"^to_statespace: needs python-control.*"
        r"pip install 'cltune\[control\]'$",
    ):
        to_statespace(GOOD)


@pytest.mark.slow  # a fresh interpreter importing CasADi: ~3 s
def test_importing_the_module_does_not_import_python_control() -> None:
    environ = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    code = "import sys, tuner.sim.statespace; print('control' in sys.modules)"
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=environ,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"


def test_tuner_exports_it() -> None:
    import tuner

    assert tuner.to_statespace is to_statespace
