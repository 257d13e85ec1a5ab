"""Stability margins of the sampled loop broken at the plant input (tuner.sim.margins):
the open loop closes to the loop that runs, the margins agree with python-control on the
same L, the gain margins are where stability is lost, and the exact delay margin agrees
with whole-sample delays and with a fine-step simulation of the delayed loop."""

from __future__ import annotations

import json
import math

import control
import numpy as np
import pytest
from _shared import STABLE, TABLE1

from plant.errors import ConfigError
from plant.hifi_sim import zoh_stack
from plant.uncertainty import UncertaintyBox
from tuner.analysis.margin_study import margin_study
from tuner.control.cl_gains import CLGains
from tuner.control.gains_file import write_gains_file
from tuner.control.linear_law import LinearLaw
from tuner.sim import margins as mg
from tuner.sim.margin_search import unit_point, worst_case_search
from tuner.sim.sampled_loop import (
    LoopModel,
    closed_loop_matrices,
    continuous_plants,
    discretise,
    nominal_scenario,
    open_loop_matrices,
)
from tuner.sim.statespace import to_statespace

K_TUNED = np.array([13.860124733008231, -3.796485917016049, 0.16290156904289985, -0.4456585065])
"""The default `cltune tune` gains of the landed main (issue 20)."""
K_UNSTABLE = np.array([14.04, -1.466, 1.510, 0.0565])
"""``cl_law(_shared.UNSTABLE).K`` to four digits: unstable on the sampled loop."""
BOX = UncertaintyBox.default()
SCENARIOS = [nominal_scenario(), *BOX.sample_scenarios(5, seed=3), BOX.vertex_scenarios()[1593]]
LOOPS = [LoopModel(), LoopModel(delay_samples=1), LoopModel(alpha_source="tip")]


def _L(K, scenario, loop):
    return to_statespace(
        LinearLaw(name="test", K=np.asarray(K)),
        model="sampled",
        loop=loop,
        scenario=scenario,
        open_at="input",
    )


def _same_spectrum(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    a, b = np.asarray(a), list(np.asarray(b))
    for x in a:
        j = int(np.argmin([abs(x - y) for y in b]))
        if abs(x - b[j]) > tol:
            return False
        b.pop(j)
    return not b


@pytest.mark.parametrize("loop", LOOPS, ids=["gauge", "delay", "tip"])
def test_open_loop_closes_to_the_loop_that_runs(loop):
    plants = discretise(SCENARIOS[:3], loop)
    A_cl = closed_loop_matrices(K_TUNED, plants)
    for i, sc in enumerate(SCENARIOS[:3]):
        L = _L(K_TUNED, sc, loop)
        assert L.dt == loop.dt and L.ninputs == 1 and L.noutputs == 1
        poles = control.feedback(L, 1).poles()
        assert _same_spectrum(poles, np.linalg.eigvals(A_cl[i]), 1e-9)


@pytest.mark.parametrize("loop", LOOPS, ids=["gauge", "delay", "tip"])
def test_frequency_response_is_that_of_the_state_space(loop):
    plants = discretise(SCENARIOS, loop)
    w = np.logspace(-1, math.log10(math.pi / loop.dt), 300)
    ours = mg.frequency_response(K_TUNED, plants, w)
    for i, sc in enumerate(SCENARIOS):
        theirs = _L(K_TUNED, sc, loop)(np.exp(1j * w * loop.dt))
        assert np.max(np.abs(ours[i] - theirs)) <= 1e-9 * np.max(np.abs(theirs))


@pytest.mark.parametrize("loop", LOOPS, ids=["gauge", "delay", "tip"])
def test_disk_margin_agrees_with_python_control(loop):
    plants = discretise(SCENARIOS, loop)
    m = mg.loop_margins(K_TUNED, plants, delay=False)
    grid = mg.frequency_grid(plants)
    assert m.stable.sum() >= 5  # (one sample of delay destabilises some plants: issue 20)
    for i, sc in enumerate(SCENARIOS):
        if not m.stable[i]:
            continue  # margins of an unstable loop are 0 by convention; python-control's not
        omega = np.sort(np.append(grid[i], 2 * np.pi * m.disk_freq_hz[i]))
        dm, dgm, dpm = control.disk_margins(_L(K_TUNED, sc, loop), omega)
        assert dm == pytest.approx(m.disk[i], abs=1e-6)
        assert dgm == pytest.approx(m.disk_gain_db[i], abs=1e-5)
        assert dpm == pytest.approx(m.disk_phase_deg[i], abs=1e-5)
        # and no frequency of python-control's own default grid does better
        assert control.disk_margins(_L(K_TUNED, sc, loop), grid[i][::3])[0] >= m.disk[i] - 1e-9


@pytest.mark.parametrize("loop", LOOPS[:2], ids=["gauge", "delay"])
def test_classical_margins_agree_with_python_control(loop):
    """python-control's crossing finder (FRD of its own response of L, dense grid) finds
    the crossings cltune finds, with the same phase and gain margins."""
    plants = discretise(SCENARIOS, loop)
    m = mg.loop_margins(K_TUNED, plants, delay=False)
    grid = mg.frequency_grid(plants)
    for i, sc in enumerate(SCENARIOS):
        if not m.stable[i]:
            continue
        L = _L(K_TUNED, sc, loop)
        mag, phase, omega = control.frequency_response(L, grid[i])
        gm, pm, _, w180, wc, _ = control.stability_margins(
            (mag, np.degrees(np.unwrap(phase)), omega), returnall=True
        )
        ours = m.crossings[i]
        assert len(wc) == len(ours)
        assert np.allclose(np.sort(wc) / (2 * np.pi), ours[:, 0], rtol=1e-4)
        assert np.allclose(pm[np.argsort(wc)], ours[:, 1], atol=0.05)
        above = gm[(gm > 1) & (w180 < math.pi / loop.dt * 0.999)]
        if above.size and m.gain_upper_freq_hz[i] < 0.999 / (2 * loop.dt):
            assert m.gain_upper[i] == pytest.approx(above.min(), rel=1e-4)


def test_gain_margins_are_where_stability_is_lost():
    loop = LoopModel()
    plants = discretise(SCENARIOS, loop)
    m = mg.loop_margins(K_TUNED, plants, delay=False)
    A, B, C, _ = open_loop_matrices(K_TUNED, plants)
    for i in range(plants.size):
        k = m.gain_upper[i]
        assert 1 < k < math.inf

        def rho(g, i=i):
            return np.max(np.abs(np.linalg.eigvals(A[i] - g * np.outer(B[i], C[i]))))

        assert rho(k * (1 - 1e-6)) < 1 < rho(k * (1 + 1e-6))
        assert m.gain_lower[i] == 0 and rho(1e-3) < 1  # no lower gain margin on this loop


def test_unstable_loop_has_no_margin():
    plants = discretise(SCENARIOS[:3], LoopModel())
    m = mg.loop_margins(K_UNSTABLE, plants)
    assert not m.stable.any()
    assert (m.disk == 0).all() and (m.delay_s == 0).all() and (m.phase_deg == 0).all()
    assert (m.gain_lower == 1).all() and (m.gain_upper == 1).all()


def test_delay_margin_adds_up_with_the_loops_whole_sample_delay():
    """The loop with delay_samples = 1 has exactly one sample less of delay margin; the
    loop stable without extra delay iff its margin is positive."""
    p0 = discretise(SCENARIOS, LoopModel())
    p1 = discretise(SCENARIOS, LoopModel(delay_samples=1))
    d0, d1 = mg.delay_margin(K_TUNED, p0), mg.delay_margin(K_TUNED, p1)
    T = p0.loop.dt
    stable1 = np.max(np.abs(np.linalg.eigvals(closed_loop_matrices(K_TUNED, p1))), 1) < 1
    assert ((d1 > 0) == stable1).all()
    assert (d0 > 0).all()
    known = np.isfinite(d0)  # (inf: beyond the scan's 5 samples)
    assert known.sum() >= 4
    assert np.allclose(np.maximum(d0[known] - T, 0), d1[known], atol=2e-4 * T)
    assert (d1[~known] >= (mg.DELAY_MAX_SAMPLES - 1 - 2e-4) * T).all()


def test_delayed_loop_at_zero_delay_is_the_loop_that_runs():
    plants = discretise(SCENARIOS[:2], LoopModel())
    M = mg.delayed_loop_matrices(K_TUNED, plants, 0.0)
    for i in range(2):
        ours = np.linalg.eigvals(M[i])
        ref = np.linalg.eigvals(closed_loop_matrices(K_TUNED, plants.subset([i]))[0])
        assert _same_spectrum(ours, np.append(ref, 0.0), 1e-9)


def _growth(scenario, loop, tau_s, sub=200, n=3000):
    """Log growth of the state of the delayed loop, simulated on a grid T / sub with the
    plant's ZOH over each sub-step and the law's voltage applied tau_s late."""
    plants = discretise([scenario], loop)
    A, B = continuous_plants([scenario], loop)
    T, nx = loop.dt, A.shape[1]
    Ph, Gh = (a[0] for a in zoh_stack(A, B, T / sub))
    q = round(tau_s / (T / sub))  # delay in sub-steps
    F = plants.F[0][: nx + 4, : nx + 4]
    H = (K_TUNED @ plants.Ce[0])[: nx + 4]
    x = np.zeros(nx)
    x[:nx] = 1e-3
    filt = np.zeros(4)
    V = np.zeros(n)
    peaks = []
    for k in range(n):
        xi = np.concatenate([x, filt])
        V[k] = H @ xi
        filt = F[nx:, :nx] @ x + F[nx:, nx:] @ filt
        for j in range(sub):
            idx = (k * sub + j - q) // sub
            u = V[idx] if idx >= 0 else 0.0
            x = Ph @ x + Gh * u
        peaks.append(np.max(np.abs(x)))
    peaks = np.array(peaks)
    return math.log(peaks[2 * n // 3 :].max() / peaks[n // 3 : 2 * n // 3].max())


@pytest.mark.slow
def test_delay_margin_matches_a_fine_step_simulation():
    loop = LoopModel()
    sc = SCENARIOS[-1]  # the worst corner of the gauge reading: a small margin
    tau = float(mg.delay_margin(K_TUNED, discretise([sc], loop))[0])
    assert 0 < tau < loop.dt
    step = 0.1 * loop.dt
    assert _growth(sc, loop, max(tau - step, 0.0)) < 0 < _growth(sc, loop, tau + step)


def test_worst_case_search_finds_a_plant_in_the_box_no_better_than_the_starts():
    loop = LoopModel()
    starts = SCENARIOS[1:3]
    res = worst_case_search(K_TUNED, BOX, loop, starts, metric="disk", iterations=3)
    assert res["value"] <= min(res["start_values"]) + 1e-12
    u = np.array(res["unit"])
    assert ((0 <= u) & (u <= 1)).all()
    again = mg.loop_margins(K_TUNED, discretise(BOX.scenarios_at_unit(u), loop), delay=False)
    assert again.disk[0] == pytest.approx(res["value"], rel=1e-9)
    for iv in BOX.intervals:
        assert iv.lo <= res["parameters"][iv.name] <= iv.hi
    assert np.allclose(unit_point(BOX, BOX.scenarios_at_unit(u)[0]), u)


def test_margin_study_names_the_worst_plant_and_the_model():
    sets = {"a": SCENARIOS[:3], "b": SCENARIOS[3:]}
    st = margin_study(K_TUNED, LoopModel(), sets, BOX, search=False)
    w = st.worst["gauge"]["disk"]
    assert (w["set"], w["index"]) == ("b", len(SCENARIOS) - 4)  # the corner
    assert w["value"] == pytest.approx(st.margins["gauge"].disk.min())
    assert all("sampled 3-mode loop" in line for line in st.verdicts())


def test_to_statespace_open_at_refuses_an_unknown_place():
    with pytest.raises(ConfigError, match="open_at: expected one of 'input'"):
        to_statespace(CLGains(), model="sampled", open_at="output")


def test_design_open_loop_closes_to_the_design_loop():
    gains = CLGains()
    closed = to_statespace(gains, model="design")
    L = to_statespace(gains, model="design", open_at="input")
    assert _same_spectrum(control.feedback(L, 1).poles(), closed.poles(), 1e-8)


# --------------------------------------------------------------------------- the command
SMALL = """
[uncertainty]
K_st = { rel = 0.05 }
modal_damping = { min = 0.005, max = 0.02 }
"""


@pytest.fixture(scope="module")
def stable_study(tmp_path_factory):
    """A folder with ``g.json`` (``_shared.STABLE``, unvalidated) and the ``SMALL`` box."""
    d = tmp_path_factory.mktemp("margins")
    write_gains_file(d / "g.json", STABLE, TABLE1)
    (d / "small.toml").write_text(SMALL, encoding="utf-8")
    return d


@pytest.mark.slow
def test_margins_command_prints_the_tables_and_writes_the_figures(stable_study, tmp_path, cli):
    out = tmp_path / "m"
    code, stdout, _ = cli(
        [
            "margins",
            str(stable_study / "g.json"),
            "--config",
            str(stable_study / "small.toml"),
            "--samples",
            "4",
            "--out",
            str(out),
            "-q",
        ]
    )
    assert code == 0
    assert "### gauge reading" in stdout and "### tip reading" in stdout
    verdicts = [ln for ln in stdout.splitlines() if ln.startswith("margins on the")]
    assert len(verdicts) == 2 and all("sampled 3-mode loop" in v for v in verdicts)
    doc = json.loads((out / "margins.json").read_text(), parse_constant=lambda c: 1 / 0)
    assert doc["scenarios"] == {"holdout": 4, "corners": 4}
    assert set(doc["worst"]) == {"gauge", "tip"}
    for f in ("margins_nyquist.png", "margins_disk.png", "margins.md"):
        assert (out / f).stat().st_size > 0


@pytest.mark.parametrize(
    ("flags", "match"),
    [
        (["--samples", "-1"], "--samples"),
        (["--samples", "0", "--no-corners"], "--no-corners: needs --samples >= 1"),
    ],
)
def test_margins_command_refuses_bad_input(stable_study, tmp_path, cli, flags, match):
    out = tmp_path / "m"
    code, _, err = cli(["margins", str(stable_study / "g.json"), "--out", str(out), *flags])
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and match in err
    assert not out.exists()


# --------------------------------------------------------------------------- summaries
@pytest.fixture(scope="module")
def cfg():
    from tuner.analysis.study_kinds import analysis_config

    return analysis_config(None)


def test_margin_summary_equals_the_exact_margins_of_the_same_plants(cfg):
    from tuner.analysis.margin_study import margin_lines, margin_summary
    from tuner.sim.sampled_loop import discretise_sets
    from tuner.tuning.margin_terms import margin_check

    sets = {"a": SCENARIOS}
    doc = margin_summary(K_TUNED, cfg, sets)
    spec = cfg.specification
    check = margin_check(
        K_TUNED,
        discretise_sets(cfg.loop, sets),
        disk_min=spec.disk_margin_min,
        delay_min_s=spec.delay_margin_s_min,
    )
    study = margin_study(K_TUNED, cfg.loop, sets, BOX, search=False)
    for src in ("gauge", "tip"):
        for metric in ("disk", "delay_s"):
            got = doc["worst"][src][metric]["value"]
            exact = study.worst[src][metric]["value"]
            want = check["worst"][src][metric]["value"]
            assert got == (want if math.isfinite(want) else None)  # None: beyond the scan
            if math.isfinite(exact):
                assert got == pytest.approx(exact, rel=1e-6)
            else:
                assert got is None  # beyond the scan
    assert doc["met"] == check["met"] is False  # the landed main's gains: 0.45 ms
    lines = margin_lines(doc)
    assert all("sampled 3-mode loop" in ln for ln in lines[:2])
    assert lines[-1].startswith("spec margins (disk >= 0.3, delay >= 1 ms): NOT met")


def test_unstable_gains_report_no_margin(cfg):
    from tuner.analysis.margin_study import margin_cell, margin_lines, margin_summary

    doc = margin_summary(K_UNSTABLE, cfg, {"a": SCENARIOS[:3]})
    assert doc["worst"]["gauge"]["disk"]["value"] == 0
    assert doc["worst"]["gauge"]["delay_s"]["value"] == 0
    assert not doc["met"]
    assert "no margin" in margin_lines(doc)[0] and margin_cell(doc) == "unstable: none"


def test_worst_plant_poles_give_each_mode_its_closed_loop_damping():
    sets = {"a": SCENARIOS}
    st = margin_study(K_TUNED, LoopModel(), sets, BOX, search=False)
    doc = json.loads(json.dumps(st.document()))
    T = LoopModel().dt
    for src in ("gauge", "tip"):
        poles = doc["worst_plant_poles"][src]
        i = st.worst[src]["disk"]["index"]
        assert poles["where"] == f"a #{i}"
        rows = poles["modes"]
        assert [r["mode"] for r in rows] == [1, 2, 3, "slowest"]
        plant = discretise([SCENARIOS[i]], LoopModel().reading(src))
        z = np.linalg.eigvals(closed_loop_matrices(K_TUNED, plant)[0])
        assert rows[-1]["z_abs"] == pytest.approx(np.abs(z).max(), rel=1e-12)
        for r in rows:
            # |z| = exp(-zeta w_n T): frequency and damping are those of s = ln(z) / T
            wn = 2 * np.pi * r["closed_loop_hz"]
            zeta = r["closed_loop_damping_pct"] / 100
            assert r["z_abs"] == pytest.approx(math.exp(-zeta * wn * T), rel=1e-9)
            assert np.min(np.abs(np.abs(z) - r["z_abs"])) < 1e-12
        modes = rows[:-1]
        assert [r["open_loop_hz"] for r in modes] == sorted(r["open_loop_hz"] for r in modes)
    assert "Closed-loop poles at the worst disk-margin plant" in st.markdown()
