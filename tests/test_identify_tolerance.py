"""`cltune identify` meets its documented tolerances (docs/hardware.md section 6, Accuracy) on
the README's pulse route with the default root-strain gauge, on the nominal plant and at
corners of the default uncertainty box, or says it cannot (a warning naming the estimate, its
95 % confidence interval and the tolerance, exit 9); never a silent out-of-tolerance estimate.

Before (a14dc33), the README route on the nominal plant gave B_eq 0.00261 (truth 0.004) and
K_t +2.1 %, exit 0: the hub fit took the gauge reading, in which the root strain weights
modes 2 and 3 by -6.3 and +17.5 (their quasi-static part passes the 10 Hz filter), as the
link's first-mode deflection.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from _shared import DAMPED, TABLE1

from plant.hifi_sim import HifiSpec
from plant.parameters import FlexibleLinkParams
from plant.rig import SimulatedRig
from plant.sensors import SensorSpec
from plant.uncertainty import UncertaintyBox
from tuner.cli._common import ExitCode
from tuner.control.gains_file import load_gains_file, write_gains_file
from tuner.hardware.experiment import RunSpec
from tuner.hardware.identify import TOLERANCES, identify_log
from tuner.hardware.log import read_log
from tuner.hardware.runner import run_rig

BOX = UncertaintyBox.default(TABLE1)
FIXED = ("m_link", "L_link", "J_hub", "eta_m", "eta_g", "R_m")
"""What identification takes from its base and does not estimate (docs/hardware.md)."""


@pytest.fixture(scope="module")
def gains(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("gains") / "gains.json"
    return write_gains_file(path, DAMPED, TABLE1)


def _errors(p: FlexibleLinkParams, truth: FlexibleLinkParams) -> dict[str, tuple[float, float]]:
    """(error, pulse-log tolerance) per written estimate, named as the intervals are."""
    tol = TOLERANCES["pulse"]
    return {
        "K_st": (abs(p.K_st / truth.K_st - 1), tol["K_st"][1]),
        "K_t = K_m": (abs(p.K_t / truth.K_t - 1), tol["K_t"][1]),
        "B_eq": (abs(p.B_eq - truth.B_eq), tol["B_eq"][1]),
    }


def _pulse_route(cli, gains: Path, out: Path, *flags: str) -> tuple[int, str, str]:
    """The README's two commands: `cltune rig G --backend sim --experiment pulse
    --out D` then `cltune identify D/log.csv --out D/p.toml`."""
    rig = ["rig", "--backend", "sim", str(gains), "--experiment", "pulse"]
    code, _, err = cli([*rig, "--accept-unvalidated", "--out", str(out), *flags])
    assert code == 0, err
    return cli(["identify", str(out / "log.csv"), "--out", str(out / "p.toml")])


@pytest.mark.slow
def test_readme_pulse_route_meets_the_tolerances(gains, tmp_path, cli):
    code, stdout, stderr = _pulse_route(cli, gains, tmp_path)
    assert code == ExitCode.OK, stderr
    p = FlexibleLinkParams.from_toml(tmp_path / "p.toml")
    for name, (err, tol) in _errors(p, TABLE1).items():
        assert err < tol, (name, err, tol)
    assert p.K_m == p.K_t
    report = json.loads((tmp_path / "p.identify.json").read_text())
    assert report["uncertain"] == []
    for name, c in report["confidence_95"].items():
        assert 0 < c["ci95_half_width"] <= c["tolerance"], name
        assert f"95 % confidence: {name} " in stdout
    # The link fit now models the gauge: the first mode's coupling 4 / (beta_1 L)^2 = 1.138
    # (was 1.110), and the hub sees 0.853 J_link of it (was 0.887).
    assert report["link_lsq"]["coupling_g"] == pytest.approx(1.138, abs=0.01)
    assert report["hub"]["coupling_ratio"] == pytest.approx(0.853, abs=0.01)


CORNERS = {
    # unit-cube coordinates in the box's order: K_st, m_link, L_link, J_hub, B_eq, eta_m,
    # eta_g, K_t, R_m, modal_damping, gauge_gain (the first was the worst of eight corners measured:
    # K_st -0.39 %, K_t +0.52 %, B_eq -4.5e-4)
    "high-but-damping": "11111111101",
    "low": "00000000000",
}


@pytest.mark.slow
@pytest.mark.parametrize("unit", CORNERS.values(), ids=CORNERS)
def test_box_corners_meet_the_tolerances_or_say_so(gains, tmp_path, unit):
    """Truth at a box corner, the fixed parameters given right (what `--params` does: a
    log cannot tell J_hub from beta, see docs/hardware.md); K_st, K_t and B_eq start at
    Table 1's. Each estimate is within its tolerance, or named in a warning."""
    sc = BOX.scenarios_at_unit(np.array([[float(c) for c in unit]]))[0]
    truth = sc.params
    sensors = SensorSpec(gauge_gain_error=sc.gauge_gain - 1.0)
    rig = SimulatedRig(truth, spec=HifiSpec(modal_damping=sc.modal_damping, sensors=sensors))
    loaded = load_gains_file(gains, require_validation=False)
    run_rig(rig, loaded, RunSpec(experiment="pulse"), tmp_path)
    base = dataclasses.replace(TABLE1, **{f: getattr(truth, f) for f in FIXED})
    res = identify_log(read_log(tmp_path / "log.csv"), base=base)
    for name, (err, tol) in _errors(res.params, truth).items():
        assert err < tol or any(w.startswith(f"{name} = ") for w in res.uncertain), name


@pytest.mark.slow
def test_readme_route_at_a_corner_of_the_identified_parameters(gains, tmp_path, cli):
    """The README route as it is (no --params) when the rig differs from the gains file's
    nominal in what identification estimates: K_st, B_eq and K_t at one corner, K_st and
    K_t at the other end of theirs, link damping at its lowest."""
    lo, hi = {iv.name: iv.lo for iv in BOX.intervals}, {iv.name: iv.hi for iv in BOX.intervals}
    truth = dataclasses.replace(
        TABLE1, K_st=lo["K_st"], B_eq=hi["B_eq"], K_t=lo["K_t"], K_m=lo["K_t"]
    )
    truth.to_toml(tmp_path / "truth.toml")
    flags = (
        "--sim-params",
        str(tmp_path / "truth.toml"),
        "--modal-damping",
        str(lo["modal_damping"]),
    )
    code, _, stderr = _pulse_route(cli, gains, tmp_path, *flags)
    assert code == ExitCode.OK, stderr
    for name, (err, tol) in _errors(
        FlexibleLinkParams.from_toml(tmp_path / "p.toml"), truth
    ).items():
        assert err < tol, (name, err, tol)


@pytest.mark.slow
def test_an_estimate_less_certain_than_its_tolerance_warns_and_exits_9(gains, tmp_path, cli):
    """Doublets of 0.3 V (a fifth of the default) move the hub 34 encoder counts: B_eq's
    interval (+-0.0017) is wider than its tolerance 0.001."""
    code, stdout, stderr = _pulse_route(cli, gains, tmp_path, "--pulse-volts", "0.3")
    assert code == ExitCode.IDENTIFY_UNCERTAIN == 9, stderr
    warnings = [
        ln for ln in stderr.splitlines() if ln.startswith("cltune identify: warning: B_eq = ")
    ]
    assert len(warnings) == 1, stderr
    assert "(95 % confidence) is less certain than its tolerance +- 0.001 N m s/rad" in warnings[0]
    assert (tmp_path / "p.toml").exists()  # written, with the warning
    assert "next: cltune tune" not in stdout
    report = json.loads((tmp_path / "p.identify.json").read_text())
    c = report["confidence_95"]["B_eq"]
    assert c["ci95_half_width"] > c["tolerance"] == 1e-3
    assert report["uncertain"] == [warnings[0].removeprefix("cltune identify: warning: ")]
