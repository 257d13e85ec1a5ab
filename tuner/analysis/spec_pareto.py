"""Pareto front of specifications: the minimum worst-case settling time against the
deflection limit (``cltune pareto`` with the spec objective).

For each value of ``peak_alpha_deg_max`` (default 2 to 12 deg), the spec problem of
:mod:`tuner.tuning.spec_tuning` is solved with everything else of the study's ``[spec]`` kept,
warm-started from the neighbouring point and carrying the exchanged tuning scenarios
forward (the sweep runs from the loosest limit down). Each point is checked with the exact
metrics on a hold-out set and on the high-fidelity loop (nominal + a few box samples),
and marked with that verdict; the paper's gains, PFL and LQR appear as reference points
(their worst settling time against their peak deflection on the same hold-out set).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import atomic_write_json, atomic_write_text
from plant.errors import ConfigError
from plant.uncertainty import Scenario
from plant.validation import positive
from tuner.analysis import defaults
from tuner.analysis.margin_study import margin_cell, margin_summary
from tuner.control.baselines import lqr_law, pfl_law
from tuner.control.cl_gains import PAPER_GAINS
from tuner.control.cl_law import cl_law
from tuner.plots.common import save_figure
from tuner.plots.pareto import plot_spec_pareto, point_stable
from tuner.progress import counting
from tuner.sim.sampled_loop import LoopModel, SampledPlants, discretise_sets, stability_check
from tuner.tuning.config import TuneConfig
from tuner.tuning.hifi_check import HIFI_MODES, hifi_spec_rows
from tuner.tuning.spec_search import SpecTuneResult, tune_to_spec
from tuner.tuning.spec_tuning import releasing_shared_plants, spec_check
from tuner.tuning.specification import spec_summary

__all__ = ["DEFAULT_ALPHA_LIMITS", "run_spec_pareto", "spec_pareto_markdown"]

Progress = Callable[[str], None]

DEFAULT_ALPHA_LIMITS = defaults.PARETO_ALPHA_LIMITS
PARETO_MAX_ITER = 40
"""SLSQP iterations per solve of a sweep point (a warm start needs ~5-30)."""
PARETO_MAX_EVALUATIONS = 120
"""Constraint evaluations after which a sweep point's solve stops (then the next start is
tried): a good warm start needs 6-40 here, one that wanders into saturated iterates can take
hundreds (minutes). It replaced a 12 s wall-time budget (about 80-120 evaluations on this
2-core machine), with which the front depended on the machine's load."""
PARETO_EXCHANGE_ROUNDS = 3
"""Exchange checks per sweep point (two re-solves at most; the points carry the exchanged
scenarios forward, so later points need fewer)."""
PARETO_HIFI_SAMPLES = 2
"""Box samples (besides the nominal plant) of each point's high-fidelity check."""


@dataclass(frozen=True)
class _Checks:
    """Where every sweep point is checked: the hold-out plants (exact metrics), the loops
    of the hold-out set and the box corners (stability of the loop that runs) and the same
    scenarios with the high-fidelity check's :data:`HIFI_MODES` link modes (``hifi_loop``,
    ``hifi_gate``: stability with the modes the tuning loop leaves out)."""

    plants: SampledPlants
    gate: dict[str, Any]
    hifi_loop: LoopModel
    hifi_gate: dict[str, Any]


@dataclass(frozen=True)
class _Warm:
    """What a solved point hands its neighbour: its solution z, its worst settling time
    [s], and the tuning scenarios and stability scenarios exchanged in so far."""

    scenarios: list[Scenario]
    extra: list[Scenario] = field(default_factory=list)
    z: np.ndarray | None = None
    settling_s: float | None = None


@releasing_shared_plants
def run_spec_pareto(
    cfg: TuneConfig,
    out: Path,
    *,
    alpha_limits: tuple[float, ...] = DEFAULT_ALPHA_LIMITS,
    progress: Progress = lambda _: None,
) -> dict[str, Any]:
    """Sweep the deflection limit; write pareto.json, pareto.png and pareto.md into ``out``.

    Parameters
    ----------
    cfg : TuneConfig
        The study (its ``[spec]``, loop, box and scenario sets); the first friction family
        of ``spec.families`` is swept.
    out : Path
        Output folder (created).
    alpha_limits : tuple of float
        The deflection limits [deg], each > 0 (swept from the study's own limit outwards).
    progress : callable
        Called with one line per point (and the solver's lines).

    Raises
    ------
    ConfigError
        No limit, or a limit that is not a finite number > 0.
    """
    t0 = time.perf_counter()
    limits = _limits(alpha_limits)
    sets = cfg.scenario_sets()
    # every point is checked on a hold-out set: one sample at least
    holdout = sets["holdout"] or cfg.box.sample_scenarios(
        1, seed=cfg.holdout_seed, method=cfg.sampler
    )
    checks = _make_checks(cfg, holdout, sets["corners"])
    lqr = lqr_law(cfg.nominal)
    points = _sweep(cfg, limits, sets, checks, lqr.K, t0, progress)
    doc = {
        "model": cfg.loop.label,
        "spec": cfg.specification.to_dict(),
        "family": cfg.families[0],
        "points": sorted(points, key=lambda p: -p["peak_alpha_deg_max"]),
        "references": _references(cfg, lqr.K, checks),
        "holdout_samples": len(holdout),
        "time_s": time.perf_counter() - t0,
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "pareto.json", doc)
    atomic_write_text(
        out / "pareto.md", "# cltune pareto (specification)\n\n" + spec_pareto_markdown(doc) + "\n"
    )
    save_figure(plot_spec_pareto(doc), out / "pareto.png")
    return doc


def _make_checks(cfg: TuneConfig, holdout: list[Scenario], corners: list[Scenario]) -> _Checks:
    """The hold-out set (at least one scenario) and the box corners, discretised once on the
    loop that runs and with :data:`HIFI_MODES` link modes (both alpha readings)."""
    gate_sets = {"holdout": holdout, "corners": corners}
    gate = discretise_sets(cfg.loop, gate_sets)
    hifi_loop = dataclasses.replace(cfg.loop, n_modes=max(HIFI_MODES, cfg.loop.n_modes))
    return _Checks(
        plants=gate["holdout"][cfg.loop.alpha_source],
        gate=gate,
        hifi_loop=hifi_loop,
        hifi_gate=discretise_sets(hifi_loop, gate_sets),
    )


def _stability(K: np.ndarray, c: TuneConfig, checks: _Checks) -> dict[str, Any]:
    """A point's stability: ``loop_check`` (the loop that runs, every hold-out scenario and
    box corner, both readings), ``hifi_loop_check`` (the same with :data:`HIFI_MODES` modes)
    and ``stable`` (both pass); ``reasons``: why not, one line each."""
    check = stability_check(K, c.loop, checks.gate)
    hifi_check = stability_check(K, checks.hifi_loop, checks.hifi_gate)
    return {
        "loop_check": check.record(),
        "hifi_loop_check": hifi_check.record(),
        "stable": check.passed and hifi_check.passed,
        "reasons": ([] if check.passed else [check.reason])
        + ([] if hifi_check.passed else [f"{hifi_check.model}: {hifi_check.reason}"]),
    }


def _limits(alpha_limits: Sequence[float]) -> list[float]:
    """The distinct limits [deg], loosest first; each a finite number > 0."""
    if not alpha_limits:
        raise ConfigError("alpha_limits: expected at least one limit [deg], got none")
    return sorted({positive("alpha_limits", a) for a in alpha_limits}, reverse=True)


def _sweep(
    cfg: TuneConfig,
    limits: list[float],
    sets: dict[str, list[Scenario]],
    checks: _Checks,
    lqr_K: np.ndarray,
    t0: float,
    progress: Progress,
) -> list[dict[str, Any]]:
    """Solve and check every limit: first the study's own limit (or the nearest), then
    outwards in both directions, each point warm-started from its neighbour with the
    scenarios exchanged in so far (each direction starts from the centre)."""
    centre = min(
        range(len(limits)), key=lambda k: abs(limits[k] - cfg.specification.peak_alpha_deg_max)
    )
    order = [centre, *range(centre - 1, -1, -1), *range(centre + 1, len(limits))]
    warm = centre_warm = _Warm(scenarios=sets["tuning"])
    points: list[dict[str, Any]] = []
    with counting(progress, len(order), "pareto points") as advance:
        for i, idx in enumerate(order):
            if idx in (centre - 1, centre + 1):
                warm = centre_warm
            c = _point_config(cfg, limits[idx], warm.settling_s)
            res = _solve(c, warm, sets, checks, lqr_K, progress)
            point: dict[str, Any] = {
                "peak_alpha_deg_max": limits[idx],
                "met": bool(res.best and res.best.met),
            }
            if res.best is not None and res.best.met:
                warm = _Warm(
                    scenarios=res.problem.scenarios,
                    extra=res.problem.stability_extra,
                    z=res.best.z,
                    settling_s=res.best.worst_settling_s,
                )
                if idx == centre:
                    centre_warm = warm
                point.update(_checked(res, c, checks))
            elapsed = time.perf_counter() - t0
            eta = elapsed / (i + 1) * (len(order) - i - 1)
            progress(
                f"pareto: {i + 1}/{len(limits)}: {_point_line(point)} "
                f"[{elapsed:.0f} s elapsed, about {eta:.0f} s to go]"
            )
            points.append(point)
            advance()
    return points


def _point_config(cfg: TuneConfig, alpha_max: float, t_prev: float | None) -> TuneConfig:
    """The study with the deflection limit ``alpha_max`` [deg]. The optimiser's records
    must hold the settling time plus the hold: tighter limits settle later than the
    neighbour did (``t_prev`` [s]), so the horizon grows with it (up to the record)."""
    spec = cfg.specification
    horizon = spec.horizon_s
    if t_prev is not None:
        horizon = min(cfg.spec.duration, max(horizon, 1.3 * t_prev + spec.settle_hold_s))
    return dataclasses.replace(
        cfg,
        specification=dataclasses.replace(spec, peak_alpha_deg_max=alpha_max, horizon_s=horizon),
    )


def _solve(
    c: TuneConfig,
    warm: _Warm,
    sets: dict[str, list[Scenario]],
    checks: _Checks,
    lqr_K: np.ndarray,
    progress: Progress,
) -> SpecTuneResult:
    """The spec problem of one point, from the neighbour's solution (else LQR's gains, the
    fallback when the neighbour's do not get there), with a short budget per solve."""
    return tune_to_spec(
        c,
        warm.scenarios,
        sets["pool"],
        friction=c.families[0],
        starts=[warm.z] if warm.z is not None else None,
        start_K=[lqr_K],
        corners=sets["corners"],
        corner_plants=checks.gate.get("corners"),
        stability_extra=warm.extra,
        diagnose=False,
        max_iter=PARETO_MAX_ITER,
        exchange_rounds=PARETO_EXCHANGE_ROUNDS,
        max_evaluations=PARETO_MAX_EVALUATIONS,
        progress=lambda m: progress("  " + m),
    )


def _checked(res: SpecTuneResult, c: TuneConfig, checks: _Checks) -> dict[str, Any]:
    """A point's gains, its worst settling time (tuning set and pool), its hold-out and
    high-fidelity checks, its loop checks (the loop that runs, and the same loop with the
    high-fidelity modes), ``stable`` (both pass) and the verdict (pass: stable and the
    high-fidelity loop meets the spec)."""
    best = res.best
    K = best.K
    hifi = spec_summary(
        hifi_spec_rows({"p": K}, c, PARETO_HIFI_SAMPLES, c.holdout_seed + 1)["p"],
        c.specification,
    )
    stab = _stability(K, c, checks)
    margins = margin_summary(K, c, plants=checks.gate)
    return {
        "gains": best.gains.to_dict() if best.gains else None,
        "K": K.tolist(),
        "worst_settling_s": max(
            best.worst_settling_s, res.pool["worst"]["settling_time_s"] if res.pool else 0.0
        ),
        "holdout": spec_check(K, checks.plants, c),
        "high_fidelity": hifi,
        "loop_check": stab["loop_check"],
        "hifi_loop_check": stab["hifi_loop_check"],
        "stable": stab["stable"],
        "margins": margins,
        "margins_met": margins["met"],
        "verdict": "pass" if (hifi["met"] and stab["stable"]) else "fail",
        "verdict_reason": "; ".join(
            stab["reasons"] + [f"high fidelity: {v}" for v in hifi["violations"]]
        ),
    }


def _point_line(point: dict[str, Any]) -> str:
    """One point's progress line: its worst settling times and verdict, or no gains."""
    head = f"peak deflection <= {point['peak_alpha_deg_max']:g} deg: "
    if not point["met"]:
        return head + "the tuner found no gains that meet the spec"
    reason = f" ({point['verdict_reason']})" if point["verdict_reason"] else ""
    return (
        head + f"worst settling {point['worst_settling_s']:.3f} s (hold-out "
        f"{point['holdout']['worst']['settling_time_s']:.3f} s), checks {point['verdict']}{reason}"
    )


def _references(cfg: TuneConfig, lqr_K: np.ndarray, checks: _Checks) -> dict[str, Any]:
    """The paper's gains (eps = 30, c0 = 0.2), PFL and LQR on the same hold-out plants:
    worst settling time, peak deflection (gauge or true), overshoot, loop stability."""
    family = cfg.families[0]
    references = {}
    for name, K in (
        ("paper eps=30", cl_law(PAPER_GAINS, cfg.nominal, family).K),
        ("PFL", pfl_law(cfg.nominal, friction=family).K),
        ("LQR", lqr_K),
    ):
        w = spec_check(K, checks.plants, cfg)["worst"]
        references[name] = {
            "K": list(map(float, K)),
            "worst_settling_s": w["settling_time_s"],
            "peak_tip_deflection_deg": max(w["peak_tip_deflection_deg"], w["peak_alpha_read_deg"]),
            "overshoot_pct": w["overshoot_pct"],
            "stable": stability_check(K, cfg.loop, checks.gate).passed,
            "margins": margin_summary(K, cfg, plants=checks.gate),
        }
    return references


def spec_pareto_markdown(doc: dict[str, Any]) -> str:
    """The sweep as a table (one row per deflection limit) and the reference points."""
    spec = doc["spec"]
    lines = [
        f"Minimum worst-case settling time against the deflection limit (gauge and true), "
        f"overshoot <= {spec['overshoot_pct_max']:g} %, steps "
        f"{', '.join(f'{s:g}' for s in spec['steps_deg'])} deg, on the {doc['model']} "
        f"(family `{doc['family']}`); {doc['time_s']:.0f} s.",
        "",
        "| peak deflection limit [deg] | worst settling, tuning+pool [s] | hold-out worst [s] "
        "| hold-out spec | stable (loop that runs, high-fidelity modes) "
        "| worst disk / delay margin (loop that runs) "
        "| checks (stable at every corner, high fidelity) |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in doc["points"]:
        if not p["met"]:
            lines.append(f"| {p['peak_alpha_deg_max']:g} | none found | — | — | — | — | — |")
            continue
        h = p["holdout"]
        lines.append(
            f"| {p['peak_alpha_deg_max']:g} | {p['worst_settling_s']:.3f} | "
            f"{h['worst']['settling_time_s']:.3f} | {'met' if h['met'] else 'not met'} | "
            f"{'yes' if point_stable(p) else 'NO'} | {margin_cell(p['margins'])} | "
            f"{p['verdict']}{': ' + p['verdict_reason'] if p['verdict_reason'] else ''} |"
        )
    lines += [
        "",
        "| reference | worst settling [s] | peak deflection [deg] | overshoot [%] | stable "
        "| worst disk / delay margin |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in doc["references"].items():
        ts = r["worst_settling_s"]
        lines.append(
            f"| {name} | {ts:.3f} | {r['peak_tip_deflection_deg']:.2f} | "
            f"{r['overshoot_pct']:.1f} | "
            f"{'yes' if r['stable'] else 'no'} | {margin_cell(r['margins'])} |"
            if math.isfinite(ts)
            else f"| {name} | not settled | {r['peak_tip_deflection_deg']:.2f} | "
            f"{r['overshoot_pct']:.1f} | {'yes' if r['stable'] else 'no'} | "
            f"{margin_cell(r['margins'])} |"
        )
    m = next(iter(doc["references"].values()))["margins"]
    if m:
        lines += [
            "",
            f"Margins: the worst over both readings ({', '.join(m['models'].values())}) on "
            f"the hold-out set and the box corners; met: the spec's disk_margin_min "
            f"{m['disk_margin_min']:g} and delay_margin_s_min {m['delay_margin_s_min']:g} s.",
        ]
    return "\n".join(lines)
