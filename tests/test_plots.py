"""The figures: legends outside the data, the laws named by their file, the Pareto front's
stability marks (issue 11, part 7)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from _shared import STABLE, STEP, TABLE1, UNSTABLE, V_MAX

from tuner.control.cl_gains import PAPER_GAINS, CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import write_gains_file
from tuner.control.linear_law import LinearLaw
from tuner.plots.common import plot_envelope, plot_response, plot_spec_envelope
from tuner.plots.montecarlo import plot_ecdf, plot_histograms, plot_yield
from tuner.plots.pareto import plot_heatmaps, plot_spec_pareto, point_stable
from tuner.sim.closed_loop import SimulationSpec
from tuner.sim.sampled_loop import LoopRecords
from tuner.tuning import job, shipping, spec_job


# --------------------------------------------------------------------------- helpers
def _records(n: int, *, scale: float = 1.0, seed: int = 0) -> LoopRecords:
    """``n`` synthetic step responses: tip rising to the set-point, alpha a decaying
    oscillation, a command that starts saturated (``scale`` stretches the time constants)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 2.0, 401)
    k = 1.0 + 0.05 * rng.standard_normal((n, 1))
    tip = STEP * (1.0 - np.exp(-t / (0.1 * scale * k)))
    alpha = math.radians(5.0) * np.exp(-t / 0.2) * np.sin(40.0 * t) * k
    v = 8.0 * np.exp(-t / (0.1 * scale)) * np.ones((n, 1))
    return LoopRecords(
        t=t, tip=tip, alpha=alpha, alpha_meas=1.02 * alpha, theta=tip - alpha, v_cmd=v,
        theta_d=STEP, v_max=V_MAX,
    )  # fmt: skip


def _assert_legends_outside(fig, *, expected: int = 1) -> list[str]:
    """``expected`` legends (the figure's and the axes'), each one's box overlapping no axes
    box (so none covers data, which is clipped to its axes); returns the legend texts."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
    assert len(legends) == expected
    texts = []
    for leg in legends:
        box = leg.get_window_extent(renderer)
        for ax in fig.axes:
            assert not box.overlaps(ax.get_window_extent(renderer)), ax.get_label()
        texts += [t.get_text() for t in leg.get_texts()]
    return texts


def _data_points(ax) -> np.ndarray:
    """Display coordinates of every line vertex and scatter point of ``ax``."""
    pts = [ln.get_xydata() for ln in ax.get_lines() if len(ln.get_xydata())]
    pts += [c.get_offsets() for c in ax.collections if len(c.get_offsets())]
    return ax.transData.transform(np.concatenate([np.asarray(p, float) for p in pts]))


# --------------------------------------------------------------------------- responses
def test_spec_envelope_legend_is_under_the_panels_and_names_each_law() -> None:
    import matplotlib.pyplot as plt

    groups = {
        "gains.json (shipped): tuned": _records(3),
        shipping.PAPER_LABEL: _records(1, scale=3.0),
    }
    fig = plot_spec_envelope(groups, peak_alpha_deg_max=6.0, overshoot_pct_max=5.0, band=0.02)
    texts = _assert_legends_outside(fig)
    assert "gains.json (shipped): tuned (median)" in texts
    assert "gains.json (shipped): tuned (min-max, 3 scenarios)" in texts
    assert shipping.PAPER_LABEL in texts  # one record: the curve, no band
    assert "±4.2 V limit" in texts and "2% band" in texts and "±6 deg limit" in texts
    # every data point lies in its axes, below which the legend sits
    legend_top = fig.legends[0].get_window_extent().y1
    for ax in fig.axes:
        assert _data_points(ax)[:, 1].min() > legend_top
    plt.close(fig)


def test_response_and_envelope_legends_are_outside() -> None:
    import matplotlib.pyplot as plt

    spec = SimulationSpec(theta_d=STEP, duration=2.0, dt=0.005, v_max=V_MAX)
    results = _records(2).results(spec, "law")
    fig = plot_response(results[0], "one law")
    texts = _assert_legends_outside(fig)
    assert {"tip angle θ+α", "tip deflection α", "applied V", "±4.2 V limit"} <= set(texts)
    plt.close(fig)
    fig = plot_envelope({"gains.json (shipped): x": results, "paper": results[:1]})
    texts = _assert_legends_outside(fig)
    assert "gains.json (shipped): x (min-max, 2 scenarios)" in texts and "paper" in texts
    plt.close(fig)


# --------------------------------------------------------------------------- the spec job's laws
def _spec_laws() -> dict[str, LinearLaw]:
    p = TABLE1
    return {
        "tuned (compensate)": LinearLaw(name="cl", K=[1.0, 2.0, 0.1, 0.2], label="t"),
        "tuned (keep)": LinearLaw(name="cl", K=[1.5, 2.5, 0.1, 0.2], label="k"),
        "paper eps=30": cl_law(PAPER_GAINS, p, "compensate"),
        "LQR": LinearLaw(name="lqr", K=[0.0, 1.0, 0.0, 0.1], label="lqr"),
    }


def _shipped(name: str | None, written: bool = True) -> shipping.Shipment:
    return shipping.Shipment(name, [], written=written)


def test_spec_figures_show_the_shipped_file_and_the_paper(tmp_path) -> None:
    laws = _spec_laws()
    shown = spec_job._figure_laws(tmp_path, {}, laws, "compensate", _shipped("compensate"))
    assert list(shown.laws) == [
        "gains.json (shipped): this run's tuned (compensate)",
        "paper ε=30, c0=0.2 (hand-tuned, reference)",
    ]
    assert shown.laws[shipping.PAPER_LABEL][0] == "paper eps=30"
    assert not shown.failed and shown.note == ""


def test_spec_figures_name_a_kept_gains_json_and_the_new_file(tmp_path) -> None:
    kept = CLGains(epsilon=3.0, c0=2.0)
    write_gains_file(tmp_path / "gains.json", kept, TABLE1, friction="keep")
    shipment = _shipped("compensate", written=False)
    shown = spec_job._figure_laws(tmp_path, {}, _spec_laws(), "compensate", shipment)
    labels = list(shown.laws)
    assert labels[0] == "gains.json (shipped, kept): CL, friction keep"
    assert labels[1] == "gains.new.json (not shipped): this run's tuned (compensate)"
    assert labels[2] == shipping.PAPER_LABEL
    # the kept curve is the file's law, not this run's
    expected = cl_law(kept, TABLE1, "keep").K
    np.testing.assert_allclose(shown.laws[labels[0]][1], expected)


def test_spec_figures_say_when_another_family_ships(tmp_path) -> None:
    shown = spec_job._figure_laws(tmp_path, {}, _spec_laws(), "keep", _shipped("compensate"))
    assert "the keep family failed the stability gate" in shown.note
    assert "gains.json (shipped): this run's tuned (compensate)" in shown.laws


def test_failed_spec_run_shows_its_best_candidate_as_not_shipped(tmp_path) -> None:
    results = {"compensate": object()}
    shown = spec_job._figure_laws(tmp_path, results, _spec_laws(), None, _shipped(None, False))
    assert shown.failed and shown.note == "FAILED run: no gains file written"
    first = next(iter(shown.laws))
    assert first == "best candidate, NOT shipped (no gains file): tuned (compensate)"
    assert shipping.PAPER_LABEL in shown.laws
    # without any candidate: no figures
    laws = {k: v for k, v in _spec_laws().items() if not k.startswith("tuned")}
    assert spec_job._figure_laws(tmp_path, results, laws, None, _shipped(None, False)).laws == {}


def test_weighted_figures_name_the_files(tmp_path) -> None:
    cfg = SimpleNamespace(mode="all")
    laws = {"tuned all": LinearLaw(name="cl", K=[1.0, 2.0, 0.1, 0.2], label="t"), **_spec_laws()}
    shown = job._figure_laws(tmp_path, cfg, laws, "tuned all", _shipped("all"))
    assert list(shown.laws) == ["gains.json (shipped): this run's tuned all", shipping.PAPER_LABEL]
    assert shown.note == "" and not shown.failed
    write_gains_file(tmp_path / "gains.json", CLGains(), TABLE1)
    kept = shipping.Shipment("epsilon,c0", [], written=False, kept="kept")
    shown = job._figure_laws(tmp_path, cfg, laws, "tuned all", kept)
    assert list(shown.laws) == [
        "gains.json (shipped, kept): CL, friction compensate",
        "gains.new.json (not shipped): this run's tuned all",
        shipping.PAPER_LABEL,
    ]
    assert "mode all failed the stability gate; mode epsilon,c0 ships" in shown.note
    np.testing.assert_allclose(
        shown.laws["gains.json (shipped, kept): CL, friction compensate"][1],
        cl_law(CLGains(), TABLE1, "compensate").K,
    )
    shown = job._figure_laws(tmp_path, cfg, laws, "tuned all", _shipped(None, False))
    assert shown.failed
    assert next(iter(shown.laws)) == "best candidate, NOT shipped (no gains file): tuned all"


# --------------------------------------------------------------------------- the spec Pareto plot
def _point(alpha: float, settling: float, *, stable: bool, hifi_met: bool = True) -> dict:
    worst = {"settling_time_s": settling + 0.01}
    return {
        "peak_alpha_deg_max": alpha,
        "met": True,
        "worst_settling_s": settling,
        "holdout": {"worst": worst, "met": True},
        "high_fidelity": {"met": hifi_met},
        "loop_check": {"verdict": "pass"},
        "hifi_loop_check": {"verdict": "pass" if stable else "fail"},
        "stable": stable,
    }


def _pareto_doc(points: list[dict]) -> dict:
    ref = {
        "worst_settling_s": 0.5,
        "peak_tip_deflection_deg": 10.9,
        "overshoot_pct": 6.6,
        "stable": True,
    }
    return {
        "model": "sampled 3-mode loop",
        "spec": {"overshoot_pct_max": 5.0, "steps_deg": [50.0, 30.0]},
        "points": points,
        "references": {
            "paper eps=30": {**ref, "worst_settling_s": math.inf, "stable": False},
            "LQR": ref,
        },
    }


def test_spec_pareto_draws_stable_filled_and_unstable_hollow_crossed() -> None:
    import matplotlib.pyplot as plt

    points = [
        _point(12.0, 0.30, stable=True),
        _point(8.0, 0.33, stable=False),
        _point(6.0, 0.36, stable=True, hifi_met=False),
        _point(4.0, 0.48, stable=False),
        _point(3.0, 0.55, stable=True),
        {"peak_alpha_deg_max": 2.0, "met": False},
    ]
    fig = plot_spec_pareto(_pareto_doc(points))
    ax = fig.axes[0]
    by_gid = {c.get_gid(): c for c in ax.collections if c.get_gid()}
    stable, unstable = by_gid["stable"], by_gid["unstable"]
    np.testing.assert_allclose(stable.get_offsets(), [[12.0, 0.30], [6.0, 0.36], [3.0, 0.55]])
    np.testing.assert_allclose(unstable.get_offsets(), [[8.0, 0.33], [4.0, 0.48]])
    assert stable.get_facecolors()[0][3] == 1.0  # filled
    assert unstable.get_facecolors().size == 0 or unstable.get_facecolors()[0][3] == 0.0  # hollow
    assert len(by_gid["hifi-miss"].get_offsets()) == 1
    # a red cross on each unstable point
    crosses = [c for c in ax.collections if c.get_gid() is None and len(c.get_offsets()) == 2]
    assert len(crosses) == 1
    np.testing.assert_allclose(crosses[0].get_offsets(), unstable.get_offsets())
    texts = _assert_legends_outside(fig)
    assert any(t.startswith("stable (3)") for t in texts)
    assert any(t.startswith("UNSTABLE (2)") for t in texts)
    plt.close(fig)


def test_point_stable_reads_the_flag_or_an_older_documents_loop_check() -> None:
    assert point_stable({"stable": True, "loop_check": {"verdict": "fail"}})
    assert not point_stable({"stable": False, "loop_check": {"verdict": "pass"}})
    assert point_stable({"loop_check": {"verdict": "pass"}})
    assert not point_stable({"loop_check": {"verdict": "fail"}})


def test_heatmap_legend_is_outside_the_panels() -> None:
    import matplotlib.pyplot as plt

    eps = np.geomspace(1.0, 30.0, 5)
    c0 = np.geomspace(0.1, 3.0, 4)
    data = np.outer(c0, eps)
    data[0, 0] = np.inf
    grid = SimpleNamespace(
        epsilon=eps,
        c0=c0,
        base=CLGains(),
        scenarios=4,
        metrics={
            "worst_settling_time_s": data,
            "worst_peak_tip_deflection_deg": data + 1.0,
            "worst_peak_command_V": 4.0 * data,
        },
    )
    spec = SimulationSpec(theta_d=STEP, duration=2.0, dt=0.001, v_max=V_MAX)
    fig = plot_heatmaps(grid, spec=spec, paper_points=[(20.0, 0.2), (30.0, 0.2)], optimum=(3, 2))
    texts = _assert_legends_outside(fig)
    assert texts.count("paper's (ε, c0), Figs. 2-10") == 1  # each entry once for the 3 panels
    assert "tuned optimum (ε, c0)" in texts
    plt.close(fig)


# --------------------------------------------------------------------------- Monte Carlo
def _mc_result() -> SimpleNamespace:
    rng = np.random.default_rng(1)
    cols = {
        "settling_time_s": lambda s: s * (0.3 + 0.1 * rng.random(40)),
        "overshoot_pct": lambda s: s * 4 * rng.random(40),
        "peak_tip_deflection_deg": lambda s: s * (4 + rng.random(40)),
        "peak_command_V": lambda s: s * (3 + rng.random(40)),
    }

    def controller(scale: float, yield_fraction: float, bound: float) -> SimpleNamespace:
        data = {m: f(scale) for m, f in cols.items()}
        return SimpleNamespace(
            yield_fraction=yield_fraction,
            violations=round(40 * (1 - yield_fraction)),
            bound=bound,
            column=lambda m: data[m],
        )

    return SimpleNamespace(
        controllers={
            "gains": controller(1.0, 1.0, 0.072),
            "paper": controller(3.0, 0.0, 1.0),
            "lqr": controller(1.5, 0.975, 0.11),
        },
        confidence=0.95,
        samples=40,
        seed=3,
        spec=SimpleNamespace(theta_d=STEP, v_max=V_MAX),
        model="design model",
        specification=SimpleNamespace(
            limits=lambda: {"settling_time_s": 0.9, "overshoot_pct": 5.0},
            describe=lambda: "settling ≤ 0.9 s, overshoot ≤ 5 %",
        ),
    )


def test_yield_legend_hides_neither_bars_nor_labels() -> None:
    import matplotlib.pyplot as plt

    fig = plot_yield(_mc_result())
    texts = _assert_legends_outside(fig)
    assert sorted(texts) == ["measured yield", "yield lower bound (95% confidence)"]
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    box = fig.legends[0].get_window_extent(renderer)
    ax = fig.axes[0]
    labels = [a for a in ax.texts]  # the per-bar annotations
    assert len(labels) == 3
    for a in labels:
        assert not box.overlaps(a.get_window_extent(renderer))
    for tick in ax.get_xticklabels():
        assert not box.overlaps(tick.get_window_extent(renderer))
    plt.close(fig)


@pytest.mark.parametrize("plot", [plot_histograms, plot_ecdf])
def test_histogram_and_ecdf_legends_are_outside(plot) -> None:
    import matplotlib.pyplot as plt

    fig = plot(_mc_result())
    texts = _assert_legends_outside(fig)
    assert {"gains", "paper", "lqr", "spec ≤ 0.9 s", "4.2 V limit"} <= set(texts)
    assert texts.count("gains") == 1  # one entry per controller for the four panels
    plt.close(fig)


# --------------------------------------------------------------------------- the spec Pareto's flag


def test_spec_pareto_stability_flag_needs_both_loops(study_config) -> None:
    from _configs import TINY_SPEC

    from tuner.analysis import spec_pareto

    cfg = study_config(TINY_SPEC)
    holdout = cfg.box.sample_scenarios(2, seed=cfg.holdout_seed, method=cfg.sampler)
    checks = spec_pareto._make_checks(cfg, holdout, cfg.scenario_sets()["corners"])
    assert checks.hifi_loop.n_modes == 5 and checks.hifi_gate["corners"]["gauge"].size == 4
    good = spec_pareto._stability(cl_law(STABLE, cfg.nominal, "compensate").K, cfg, checks)
    assert good["loop_check"]["verdict"] == "pass"
    assert good["stable"] is (good["hifi_loop_check"]["verdict"] == "pass")
    bad = spec_pareto._stability(cl_law(UNSTABLE, cfg.nominal, "compensate").K, cfg, checks)
    assert bad["loop_check"]["verdict"] == "fail" and bad["stable"] is False
    assert bad["reasons"][0].startswith("unstable: ")


def test_weighted_front_marks_unstable_points_hollow_and_crossed() -> None:
    import matplotlib.pyplot as plt

    from tuner.plots.pareto import plot_front

    def pt(ts: float, alpha: float, stable: bool) -> SimpleNamespace:
        exact = {
            "worst_settling_time_s": ts,
            "worst_peak_tip_deflection_deg": alpha,
            "worst_peak_command_V": 10.0 * alpha,
        }
        return SimpleNamespace(exact=exact, stability={"stable": stable}, f1=ts, f2=alpha)

    pts = [pt(0.4, 9.0, True), pt(0.6, 6.0, False), pt(0.9, 4.0, True), pt(1.2, 3.0, False)]
    sweeps = {"epsilon,c0": SimpleNamespace(points=[SimpleNamespace(f1=1, f2=2, feasible=True)])}
    paper = {"paper ε=30": {"worst_settling_time_s": math.inf, **{
        "worst_peak_tip_deflection_deg": 13.0, "worst_peak_command_V": 48.0}}}  # fmt: skip
    spec = SimulationSpec(theta_d=STEP, duration=2.0, dt=0.001, v_max=V_MAX)
    fig = plot_front(
        sweeps, {"epsilon,c0": pts}, paper, spec=spec, aggregate="worst", n_scenarios=2
    )
    ax = fig.axes[1]
    by_gid = {c.get_gid(): c for c in ax.collections if c.get_gid()}
    np.testing.assert_allclose(by_gid["stable epsilon,c0"].get_offsets(), [[0.4, 9], [0.9, 4]])
    np.testing.assert_allclose(by_gid["unstable epsilon,c0"].get_offsets(), [[0.6, 6], [1.2, 3]])
    texts = _assert_legends_outside(fig, expected=2)  # one under each panel
    assert "UNSTABLE, mode epsilon,c0 (2): loop that runs or 5 modes" in texts
    plt.close(fig)
