"""Tests of parameter identification from rig logs (tuner/hardware/identify.py, cltune identify).

Logs come from the simulated rig (3 assumed modes, link damping 0.01, default sensors: 4096
counts, 12-bit gauge ADC with 2 mV noise) whose plant has known parameters different from the
gains file's nominal ones; identification must recover them within the stated tolerances
(docs/hardware.md). Measured worst errors over four parameter sets x two noise seeds:

    pulse log: K_st 0.27 % (least squares), 0.63 % (log decrement); link zeta 0.0003;
               K_t = K_m 0.17 %; D_eq 0.12 %; B_eq 0.0002 N m s/rad
    step log:  K_st 1.5 %; link zeta 0.0045; K_t 0.11 %; D_eq 0.10 %; B_eq 0.0001

Tolerances below leave a margin of about 3-5x. Why they differ: the link fit takes the hub
angle as its input, so only the one-mode link equation matters, and a step log excites the
link less (one transient) than four doublets; the log decrement uses 3-4 extrema per free
segment; B_eq is a small difference (D_eq minus the back-EMF part), hence an absolute bound.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from _cli import run_cli
from _shared import DAMPED, PASSED, TABLE1
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from plant.errors import ConfigError
from plant.hifi_sim import HifiSpec
from plant.parameters import FlexibleLinkParams
from plant.rig import SimulatedRig
from tuner.cli import main
from tuner.cli._common import ExitCode
from tuner.control.gains_file import load_gains_file, write_gains_file
from tuner.hardware import identify, identify_fits
from tuner.hardware.experiment import RunSpec
from tuner.hardware.identify import IdentifyRefused, identify_log, run_identify
from tuner.hardware.log import read_log
from tuner.hardware.runner import run_rig
from tuner.tuning.config import load_tune_config

TRUE = dataclasses.replace(TABLE1, K_st=1.45, B_eq=0.010, K_t=0.0080, K_m=0.0080)
LINK_ZETA = 0.01


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    """A pulse log and a step log of the 'true' plant, recorded with Table 1 gains file."""
    root = tmp_path_factory.mktemp("identify")
    gains = root / "gains.json"
    write_gains_file(gains, DAMPED, TABLE1, validation=PASSED)
    loaded = load_gains_file(gains, require_validation=False)
    out = {}
    for exp in ("pulse", "step"):
        # These logs are taken with the gauge reading the tip angle (gauge_position=None);
        # the root-strain gauge of the README route: test_root_strain_gauge_meets_the_pulse_
        # tolerances below and tests/test_identify_tolerance.py.
        spec = HifiSpec(modal_damping=LINK_ZETA, seed=4, gauge_position=None)
        rig = SimulatedRig(TRUE, spec=spec)
        run_rig(rig, loaded, RunSpec(experiment=exp), root / exp)
        out[exp] = root / exp / "log.csv"
    out["gains"] = gains
    return out


def _rel(a: float, b: float) -> float:
    return abs(a / b - 1.0)


@pytest.mark.slow
def test_pulse_log_recovers_the_parameters(logs):
    res = identify_log(read_log(logs["pulse"]))
    assert res.base == TABLE1  # fixed values from the log's nominal parameters
    assert _rel(res.link_lsq["K_st"], TRUE.K_st) < 0.01
    assert res.link_lsq["zeta"] == pytest.approx(LINK_ZETA, abs=0.002)
    # The first cantilever mode's base-excitation gain 4 / (beta_1 L)^2 = 1.138.
    assert res.link_lsq["coupling_g"] == pytest.approx(1.138, abs=0.02)
    ld = res.link_logdec
    assert ld is not None and ld["segments"] == 4 and ld["extrema"] >= 8
    assert _rel(ld["K_st"], TRUE.K_st) < 0.02
    assert _rel(res.hub["K_t"], TRUE.K_t) < 0.01
    assert _rel(res.hub["D_eq"], TRUE.D_eq) < 0.01
    assert res.hub["B_eq"] == pytest.approx(TRUE.B_eq, abs=1e-3)
    # The first mode couples 3 / (beta_1 L)^2 = 0.853 of J_link into the hub equation.
    assert res.hub["coupling_ratio"] == pytest.approx(0.853, abs=0.03)
    assert res.hub["coulomb_Nm"] < 5e-4  # the plant has none
    p = res.params
    assert (p.K_st, p.K_t, p.K_m, p.B_eq) == (
        res.link_lsq["K_st"],
        res.hub["K_t"],
        res.hub["K_t"],
        res.hub["B_eq"],
    )
    assert (p.J_hub, p.m_link, p.R_m) == (TABLE1.J_hub, TABLE1.m_link, TABLE1.R_m)
    assert not res.warnings
    assert "log decrement" in res.report()


@pytest.mark.slow
def test_step_log_recovers_the_parameters(logs):
    res = identify_log(read_log(logs["step"]))
    assert res.link_logdec is None  # no free-oscillation segment in a closed-loop step
    assert _rel(res.link_lsq["K_st"], TRUE.K_st) < 0.03
    assert res.link_lsq["zeta"] == pytest.approx(LINK_ZETA, abs=0.01)
    assert _rel(res.hub["K_t"], TRUE.K_t) < 0.01
    assert res.hub["B_eq"] == pytest.approx(TRUE.B_eq, abs=1e-3)
    assert "no free-oscillation segment" in res.report()


@pytest.mark.slow
def test_log_decrement_can_be_the_written_stiffness(logs):
    res = identify_log(read_log(logs["pulse"]), stiffness_source="logdec")
    assert res.params.K_st == res.link_logdec["K_st"]
    with pytest.raises(ConfigError, match="logdec needs free-oscillation segments"):
        identify_log(read_log(logs["step"]), stiffness_source="logdec")


@pytest.mark.slow
def test_coulomb_friction_is_estimated_from_a_pulse_log(logs, tmp_path):
    """Doublets turn the hub both ways, so F_c is identifiable (measured 0.0048 for 0.005).
    The hub then sticks in the free segments, which the viscous free-hub model behind the log
    decrement does not describe (measured -17 % on K_st): the result warns about it."""
    loaded = load_gains_file(logs["gains"], require_validation=False)
    rig = SimulatedRig(TRUE, spec=HifiSpec(coulomb_Nm=0.005, seed=2, gauge_position=None))
    run_rig(rig, loaded, RunSpec(experiment="pulse"), tmp_path)
    res = identify_log(read_log(tmp_path / "log.csv"))
    assert res.hub["coulomb_Nm"] == pytest.approx(0.005, abs=0.0015)
    assert res.hub["hub_turned_both_ways"]
    assert _rel(res.hub["K_t"], TRUE.K_t) < 0.02
    assert _rel(res.link_lsq["K_st"], TRUE.K_st) < 0.01  # the link fit does not care
    assert any("two K_st estimates differ" in w for w in res.warnings)


@pytest.mark.slow
def test_cli_identify_writes_a_params_file_that_tune_accepts(logs, tmp_path, capsys):
    out = tmp_path / "p.toml"
    code = main(["identify", str(logs["pulse"]), "--out", str(out)])
    stdout, stderr = capsys.readouterr()
    assert code == 0, stderr
    assert "K_st" in stdout and f"cltune tune --params {out}" in stdout
    params = FlexibleLinkParams.from_toml(out)
    assert _rel(params.K_st, TRUE.K_st) < 0.01 and _rel(params.K_t, TRUE.K_t) < 0.01
    assert (tmp_path / "p.identify.json").exists()
    # What `cltune tune --params FILE` does with it:
    assert load_tune_config(None, params_file=out).nominal == params


@pytest.mark.slow
def test_run_identify_defaults_and_base_params(logs, tmp_path):
    base = tmp_path / "base.toml"
    dataclasses.replace(TABLE1, R_m=2.7).to_toml(base)
    res, toml_path, json_path = run_identify(logs["pulse"], tmp_path / "x.toml", params_file=base)
    assert res.base.R_m == 2.7 and res.params.R_m == 2.7
    # beta = eta_m eta_g K_g K_t / R_m is what is identified: K_t scales with R_m.
    assert res.params.K_t == pytest.approx(res.hub["beta"] * 2.7 / (0.69 * 0.9 * 70.0))
    assert json_path.name == "x.identify.json" and toml_path.exists()


@pytest.mark.slow
def test_identify_errors(logs, tmp_path, capsys):
    with pytest.raises(ConfigError, match="stiffness_source: expected one of lsq, logdec"):
        identify_log(read_log(logs["pulse"]), stiffness_source="fem")
    short = tmp_path / "short.csv"
    lines = logs["pulse"].read_text().splitlines()
    header = [ln for ln in lines if ln.startswith("#")]
    body = [ln for ln in lines if not ln.startswith("#")]
    short.write_text("\n".join([*header, *body[:101]]) + "\n")
    with pytest.raises(ConfigError, match="only 100 samples; identification needs at least 200"):
        identify_log(read_log(short))
    code = main(["identify", str(logs["pulse"]), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and "--out:" in err and "is a folder" in err
    code = main(["identify", str(tmp_path / "none.csv")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "log file not found" in err
    flat = tmp_path / "flat.csv"
    n_numeric = len(body[0].split(",")) - 1  # every column but the last, phase
    rows = [",".join(["0"] * n_numeric + ["control"]) for _ in range(300)]
    flat.write_text(
        "\n".join(
            [
                header[0],
                *header[1:],
                body[0],
                *[f"{k * 1e-3!r}" + r[1:] for k, r in enumerate(rows)],
            ]
        )
        + "\n"
    )
    with pytest.raises(ConfigError, match="identically zero"):
        identify_log(read_log(flat))


@pytest.mark.slow
def test_root_strain_gauge_meets_the_pulse_tolerances(tmp_path):
    # With the gauge at the clamp (root strain, modes 2 and 3 amplified 6.3x and 17.5x) the
    # link fit's feedthrough term takes the higher modes' quasi-static part, and the hub fit
    # takes the fitted first mode: the same tolerances as with a tip-angle gauge (before:
    # K_t +2.1 %, B_eq -0.0014 on Table 1; tests/test_identify_tolerance.py).
    gains = tmp_path / "gains.json"
    write_gains_file(gains, DAMPED, TABLE1, validation=PASSED)
    rig = SimulatedRig(TRUE, spec=HifiSpec(modal_damping=LINK_ZETA, seed=4))
    loaded = load_gains_file(gains, require_validation=False)
    run_rig(rig, loaded, RunSpec(experiment="pulse"), tmp_path / "pulse")
    res = identify_log(read_log(tmp_path / "pulse" / "log.csv"))
    assert _rel(res.link_lsq["K_st"], TRUE.K_st) < 0.01
    assert res.link_lsq["coupling_g"] == pytest.approx(1.138, abs=0.02)
    assert _rel(res.hub["K_t"], TRUE.K_t) < 0.01
    assert res.hub["B_eq"] == pytest.approx(TRUE.B_eq, abs=1e-3)
    assert res.hub["coupling_ratio"] == pytest.approx(0.853, abs=0.03)
    assert not res.uncertain


# --------------------------------------------------------------------------- refusals
CHANNELS = ("theta", "alpha", "V_applied")


def _remap(src: Path, dst: Path, **cols: tuple[str, float]) -> Path:
    """``src`` with columns replaced: ``theta=("alpha", 1.0)`` writes the alpha column into
    theta; ``theta=("theta", -1.0)`` negates it. Every other line (``#`` metadata before or
    after the rows) is copied as it is."""
    lines = src.read_text().splitlines()
    body = next(i for i, ln in enumerate(lines) if not ln.startswith("#"))
    names = lines[body].split(",")
    idx = {n: names.index(n) for n in names}
    out = lines[: body + 1]
    for ln in lines[body + 1 :]:
        if ln.startswith("#") or not ln:
            out.append(ln)
            continue
        cells = ln.split(",")
        new = list(cells)
        for target, (source, sign) in cols.items():
            new[idx[target]] = repr(sign * float(cells[idx[source]]))
        out.append(",".join(new))
    dst.write_text("\n".join(out) + "\n")
    return dst


def _refused(argv: list[str], out: Path, capsys) -> list[str]:
    """Run ``cltune identify``, assert it refused (exit 8, nothing written): its stderr."""
    code, stdout, stderr = run_cli(argv, capsys)
    assert code == ExitCode.IDENTIFY_REFUSED == 8, stderr
    assert not out.exists() and not out.with_name(out.stem + ".identify.json").exists()
    assert "wrote" not in stdout
    lines = stderr.strip().splitlines()
    assert all(ln.startswith("cltune identify: ") for ln in lines)
    assert len(lines) >= 2 and "nothing written" in lines[-1]
    return lines


@pytest.mark.slow
@pytest.mark.parametrize("exp", ["pulse", "step"])
def test_negated_theta_is_refused(logs, tmp_path, capsys, exp):
    """Before: K_st 49.9 (g at its bound 20, zeta 1e-40), K_t 0.00038, B_eq 3.64, exit 0."""
    bad = _remap(logs[exp], tmp_path / "log.csv", theta=("theta", -1.0))
    out = tmp_path / "p.toml"
    for extra in ([], ["--accept-outliers"]):  # a sign mistake is never accepted
        lines = _refused(["identify", str(bad), "--out", str(out), *extra], out, capsys)
        assert len(lines) == 2
        assert "theta moves negative while V_applied > 0" in lines[0]
        assert "encoder sign is reversed" in lines[0] and "encoder_sign" in lines[0]
        assert "--accept-outliers does not override" in lines[-1]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("column", "says", "not_says"),
    [
        ("alpha", ("gauge_sign",), "theta moves"),
        # theta and alpha agree with each other, not with V: the motor leads (or both signs).
        ("V_applied", ("motor", "alpha agrees with theta"), None),
    ],
    ids=["gauge", "voltage"],
)
def test_a_negated_gauge_or_voltage_is_refused(logs, tmp_path, capsys, column, says, not_says):
    bad = _remap(logs["pulse"], tmp_path / "log.csv", **{column: (column, -1.0)})
    out = tmp_path / "p.toml"
    lines = _refused(["identify", str(bad), "--out", str(out)], out, capsys)
    assert len(lines) == 2 and all(s in lines[0] for s in says), lines
    assert not_says is None or not_says not in lines[0]


@pytest.mark.slow
@pytest.mark.parametrize("exp", ["pulse", "step"])
def test_swapped_theta_and_alpha_are_refused(logs, tmp_path, capsys, exp):
    """Before (pulse): K_st 1.16 (-20 %), K_t 0.0042 (-48 %), B_eq 0.066 (x6.6), exit 0."""
    bad = _remap(logs[exp], tmp_path / "log.csv", theta=("alpha", 1.0), alpha=("theta", 1.0))
    out = tmp_path / "p.toml"
    lines = _refused(["identify", str(bad), "--out", str(out), "--accept-outliers"], out, capsys)
    assert any("theta and alpha columns are swapped" in ln for ln in lines[:-1])
    assert any("gauge_channel" in ln for ln in lines[:-1])


@pytest.mark.slow
def test_a_fit_at_a_bound_is_refused(logs, tmp_path, capsys):
    """The hub fit's beta is bounded to 0.05-20 x the base's: with a base whose R_m is 1/25
    of the rig's, beta (and D_eq) are 25 x the rig's and beta ends at its lower bound. Not
    overridable."""
    base = tmp_path / "base.toml"
    dataclasses.replace(TABLE1, R_m=TRUE.R_m / 25).to_toml(base)
    out = tmp_path / "p.toml"
    argv = ["identify", str(logs["pulse"]), "--out", str(out), "--params", str(base)]
    lines = _refused([*argv, "--accept-outliers"], out, capsys)
    assert any("hub fit: beta / base" in ln and "lower bound 0.05" in ln for ln in lines)
    assert "--accept-outliers does not override" in lines[-1]


@pytest.mark.slow
def test_a_base_that_makes_the_fit_diverge_is_one_line(logs, tmp_path, capsys):
    # Was a traceback (ValueError: residuals are not finite in the initial point): a base
    # motor constant 40 x the rig's makes D_eq 1600 x, and RK4 at 1 ms diverges.
    base = tmp_path / "base.toml"
    dataclasses.replace(TABLE1, K_t=40 * TRUE.K_t, K_m=40 * TRUE.K_m).to_toml(base)
    out = tmp_path / "p.toml"
    argv = ["identify", str(logs["pulse"]), "--out", str(out), "--params", str(base)]
    code, _, stderr = run_cli(argv, capsys)
    assert code == 2 and len(stderr.strip().splitlines()) == 1, stderr
    assert "hub_fit: the model diverges at the starting point" in stderr and not out.exists()


@pytest.mark.slow
def test_the_fit_of_a_negated_theta_log_ends_at_a_bound(logs, tmp_path):
    """What made the absurd numbers: the link fit of a negated hub angle ends at a bound
    (before the gauge feedthrough term: g at its upper bound 20; with it: the damping at 0)."""
    flipped = _remap(logs["pulse"], tmp_path / "log.csv", theta=("theta", -1.0))
    sig = identify._uniform(read_log(flipped))
    _, th1, _ = identify._smooth_derivatives(sig.theta, sig.dt)
    _, link = identify_fits._link_lsq(sig, th1, TABLE1)
    assert link["at_bound"]
    assert all(f.startswith("link fit: ") and "at its" in f for f in link["at_bound"])


@pytest.mark.slow
def test_an_outlier_is_refused_unless_accepted(logs, tmp_path, capsys):
    """A base whose K_st is 3.5 x the rig's (1.45): the estimate is outside 1/3-3 x."""
    base = tmp_path / "base.toml"
    dataclasses.replace(TABLE1, K_st=5.0).to_toml(base)
    out = tmp_path / "p.toml"
    argv = ["identify", str(logs["pulse"]), "--out", str(out), "--params", str(base)]
    lines = _refused(argv, out, capsys)
    assert len(lines) == 2
    assert "K_st = 1.45" in lines[0] and "nominal 5" in lines[0] and "1.667 to 15" in lines[0]
    assert "--accept-outliers" in lines[-1] and "does not override" not in lines[-1]
    code, stdout, stderr = run_cli([*argv, "--accept-outliers"], capsys)
    assert code == 0, stderr
    assert "warning: K_st = 1.45" in stdout and "accepted" in stdout
    assert _rel(FlexibleLinkParams.from_toml(out).K_st, TRUE.K_st) < 0.01


@pytest.mark.slow
@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    exp=st.sampled_from(["pulse", "step"]),
    order=st.permutations(CHANNELS),
    signs=st.tuples(*[st.sampled_from([1.0, -1.0])] * 3),
)
@example(exp="step", order=CHANNELS, signs=(-1.0, -1.0, -1.0))  # the mirror image passes
@example(exp="pulse", order=("alpha", "theta", "V_applied"), signs=(1.0, 1.0, 1.0))
def test_sign_and_channel_mistakes_never_pass_as_plausible(logs, tmp_path, exp, order, signs):
    """Any sign flip or permutation of theta, alpha and V_applied is refused, or (the log
    itself, or its mirror image with every sign flipped) identifies within the plausible
    factor of the nominal values; never a written outlier."""
    cols = {c: (src, s) for c, src, s in zip(CHANNELS, order, signs, strict=True)}
    bad = _remap(logs[exp], tmp_path / f"{exp}-{'-'.join(order)}-{signs}.csv", **cols)
    try:
        res = identify_log(read_log(bad))
    except IdentifyRefused as exc:
        assert exc.findings
        return
    assert tuple(order) == CHANNELS and len(set(signs)) == 1  # only a consistent log passes
    for name, factor in (("K_st", 3), ("K_t", 3), ("K_m", 3), ("B_eq", 5)):
        assert 1 / factor <= getattr(res.params, name) / getattr(TABLE1, name) <= factor
    assert _rel(res.params.K_st, TRUE.K_st) < 0.03 and _rel(res.params.K_t, TRUE.K_t) < 0.01


def test_identify_reads_a_truncated_log_and_says_so(logs, tmp_path, capsys):
    """A pulse log cut as a killed run leaves it (no footer, the last row half written):
    identify uses the rows up to the cut and the report says the log is truncated."""
    text = logs["pulse"].read_text()
    rows_end = text.index("\n# status: ")
    cut = tmp_path / "log.csv"
    cut.write_text(text[: rows_end - 20])  # drop the footer and the end of the last row
    code, stdout, _ = run_cli(["identify", str(cut), "--out", str(tmp_path / "p.toml")], capsys)
    assert code == 0, stdout
    assert "truncated log" in stdout and "killed or crashed" in stdout
    assert (tmp_path / "p.toml").exists()
