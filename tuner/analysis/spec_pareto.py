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
from collections.abc import Callable
from pathlib import Path
from typing import Any

from plant._io import atomic_write_json, atomic_write_text
from tuner.control.baselines import lqr_law, pfl_law
from tuner.control.cl_law import cl_law
from tuner.sim.sampled_loop import discretise, discretise_sets, stability_check
from tuner.tuning.config import TuneConfig
from tuner.tuning.spec_job import hifi_spec_rows
from tuner.tuning.spec_tuning import spec_check, tune_to_spec
from tuner.tuning.specification import spec_summary

__all__ = ["DEFAULT_ALPHA_LIMITS", "run_spec_pareto", "spec_pareto_markdown"]

DEFAULT_ALPHA_LIMITS: tuple[float, ...] = (12.0, 10.0, 8.0, 6.0, 4.0, 3.0, 2.0)
"""Deflection limits of the default sweep [deg], loosest first."""
PARETO_MAX_ITER = 40
"""SLSQP iterations per solve of a sweep point (a warm start needs ~5-30)."""
PARETO_SOLVE_BUDGET_S = 12.0
"""Wall time after which a sweep point's solve stops (then the next start is tried): a good
warm start needs 2-10 s here, one that wanders into saturated iterates can take minutes."""
PARETO_EXCHANGE_ROUNDS = 3
"""Exchange checks per sweep point (two re-solves at most; the points carry the exchanged
scenarios forward, so later points need fewer)."""
PARETO_HIFI_SAMPLES = 2
"""Box samples (besides the nominal plant) of each point's high-fidelity check."""


def run_spec_pareto(
    cfg: TuneConfig,
    out: Path,
    *,
    alpha_limits: tuple[float, ...] = DEFAULT_ALPHA_LIMITS,
    progress: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """Sweep the deflection limit; write pareto.json, pareto.png and pareto.md into ``out``."""
    t0 = time.perf_counter()
    limits = sorted({float(a) for a in alpha_limits}, reverse=True)
    if not limits or any(not (math.isfinite(a) and a > 0) for a in limits):
        from plant.errors import ConfigError

        raise ConfigError(f"alpha limits: expected finite values > 0 [deg], got {alpha_limits!r}")
    sets = cfg.scenario_sets()
    scenarios, pool, corners = sets["tuning"], sets["pool"], sets["corners"]
    # every point is checked on a hold-out set: one sample at least
    holdout = sets["holdout"] or cfg.box.sample_scenarios(
        1, seed=cfg.holdout_seed, method=cfg.sampler
    )
    gate = discretise_sets(cfg.loop, {"holdout": holdout, "corners": corners})
    hold_plants = discretise(holdout, cfg.loop)
    family = cfg.families[0]
    lqr = lqr_law(cfg.nominal)
    points: list[dict[str, Any]] = []
    # start at the study's own limit (or the nearest), then walk outwards, each point
    # warm-started from its neighbour with the scenarios exchanged in so far
    centre = min(
        range(len(limits)), key=lambda k: abs(limits[k] - cfg.specification.peak_alpha_deg_max)
    )
    order = [centre, *range(centre - 1, -1, -1), *range(centre + 1, len(limits))]
    z_prev, extra, t_prev = None, [], None
    z_centre, centre_scenarios, t_centre = None, (scenarios, []), None
    for i, idx in enumerate(order):
        a = limits[idx]
        if idx == centre - 1 or (idx == centre + 1):
            z_prev, t_prev = z_centre, t_centre  # each direction starts from the centre
        if idx == centre + 1:
            scenarios, extra = centre_scenarios
        # the optimiser's records must hold the settling time plus the hold: tighter
        # limits settle later than the neighbour did
        horizon = cfg.specification.horizon_s
        if t_prev is not None:
            horizon = min(
                cfg.spec.duration, max(horizon, 1.3 * t_prev + cfg.specification.settle_hold_s)
            )
        c = dataclasses.replace(
            cfg,
            specification=dataclasses.replace(
                cfg.specification, peak_alpha_deg_max=a, horizon_s=horizon
            ),
        )
        res = tune_to_spec(
            c,
            scenarios,
            pool,
            friction=family,
            starts=[z_prev] if z_prev is not None else None,
            start_K=[lqr.K],  # the fallback when the neighbour's gains do not get there
            corners=corners,
            corner_plants=gate.get("corners"),
            stability_extra=extra,
            diagnose=False,
            max_iter=PARETO_MAX_ITER,
            exchange_rounds=PARETO_EXCHANGE_ROUNDS,
            time_budget_s=PARETO_SOLVE_BUDGET_S,
            progress=lambda m: progress("  " + m),
        )
        point: dict[str, Any] = {"peak_alpha_deg_max": a, "met": bool(res.best and res.best.met)}
        if res.best is not None and res.best.met:
            scenarios, extra = res.problem.scenarios, res.problem.stability_extra
            z_prev = res.best.z
            t_prev = res.best.worst_settling_s
            if idx == centre:
                z_centre, centre_scenarios, t_centre = z_prev, (scenarios, extra), t_prev
            K = res.best.K
            hold = spec_check(K, hold_plants, c)
            hifi = spec_summary(
                hifi_spec_rows({"p": K}, c, PARETO_HIFI_SAMPLES, cfg.holdout_seed + 1)["p"],
                c.specification,
            )
            check = stability_check(K, cfg.loop, gate)
            point.update(
                gains=res.best.gains.to_dict() if res.best.gains else None,
                K=K.tolist(),
                worst_settling_s=max(
                    res.best.worst_settling_s,
                    res.pool["worst"]["settling_time_s"] if res.pool else 0.0,
                ),
                holdout=hold,
                high_fidelity=hifi,
                loop_check=check.record(),
                verdict="pass" if (hifi["met"] and check.passed) else "fail",
                verdict_reason="; ".join(
                    ([] if check.passed else [check.reason])
                    + [f"high fidelity: {v}" for v in hifi["violations"]]
                ),
            )
        elapsed = time.perf_counter() - t0
        eta = elapsed / (i + 1) * (len(order) - i - 1)
        progress(
            f"pareto: {i + 1}/{len(limits)}: peak deflection <= {a:g} deg: "
            + (
                f"worst settling {point['worst_settling_s']:.3f} s (hold-out "
                f"{point['holdout']['worst']['settling_time_s']:.3f} s), checks "
                f"{point['verdict']}"
                + (f" ({point['verdict_reason']})" if point["verdict_reason"] else "")
                if point["met"]
                else "the tuner found no gains that meet the spec"
            )
            + f" [{elapsed:.0f} s elapsed, about {eta:.0f} s to go]"
        )
        points.append(point)
    points.sort(key=lambda p: -p["peak_alpha_deg_max"])
    references = {}
    for name, K in (
        ("paper eps=30", cl_law(cfg.start.replace(epsilon=30.0, c0=0.2), cfg.nominal, family).K),
        ("PFL", pfl_law(cfg.nominal, friction=family).K),
        ("LQR", lqr.K),
    ):
        s = spec_check(K, hold_plants, cfg)
        references[name] = {
            "K": list(map(float, K)),
            "worst_settling_s": s["worst"]["settling_time_s"],
            "peak_alpha_deg": max(s["worst"]["peak_alpha_deg"], s["worst"]["peak_alpha_read_deg"]),
            "overshoot_pct": s["worst"]["overshoot_pct"],
            "stable": stability_check(K, cfg.loop, gate).passed,
        }
    doc = {
        "model": cfg.loop.label,
        "spec": cfg.specification.to_dict(),
        "family": family,
        "points": points,
        "references": references,
        "holdout_samples": len(holdout),
        "time_s": time.perf_counter() - t0,
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "pareto.json", doc)
    atomic_write_text(
        out / "pareto.md", "# cltune pareto (specification)\n\n" + spec_pareto_markdown(doc) + "\n"
    )
    from tuner.plots.common import plot_spec_pareto, save_figure

    save_figure(plot_spec_pareto(doc), out / "pareto.png")
    return doc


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
        "| hold-out spec | checks (stable at every corner, high fidelity) |",
        "|---|---|---|---|---|",
    ]
    for p in doc["points"]:
        if not p["met"]:
            lines.append(f"| {p['peak_alpha_deg_max']:g} | none found | — | — | — |")
            continue
        h = p["holdout"]
        lines.append(
            f"| {p['peak_alpha_deg_max']:g} | {p['worst_settling_s']:.3f} | "
            f"{h['worst']['settling_time_s']:.3f} | {'met' if h['met'] else 'not met'} | "
            f"{p['verdict']}{': ' + p['verdict_reason'] if p['verdict_reason'] else ''} |"
        )
    lines += [
        "",
        "| reference | worst settling [s] | peak deflection [deg] | overshoot [%] | stable |",
        "|---|---|---|---|---|",
    ]
    for name, r in doc["references"].items():
        ts = r["worst_settling_s"]
        lines.append(
            f"| {name} | {ts:.3f} | {r['peak_alpha_deg']:.2f} | {r['overshoot_pct']:.1f} | "
            f"{'yes' if r['stable'] else 'no'} |"
            if math.isfinite(ts)
            else f"| {name} | not settled | {r['peak_alpha_deg']:.2f} | "
            f"{r['overshoot_pct']:.1f} | {'yes' if r['stable'] else 'no'} |"
        )
    return "\n".join(lines)
