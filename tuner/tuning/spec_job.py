"""The ``cltune tune`` job with ``objective = "spec"``: tune to the specification, check, ship.

Data flow: config -> tuning scenarios, an exchange pool, a fresh hold-out set, the box
corners -> :func:`tuner.tuning.spec_search.tune_to_spec` for each friction family of the CL law
(``spec.families``; the second starts from the first's result and tuning set) -> the better
family that meets the spec -> exact spec metrics (exact clamp, every step size) of it, the
paper's gains and the LQR baseline on the tuning and hold-out sets, and on the
high-fidelity loop (:mod:`tuner.tuning.hifi_check`: more modes, quantised sensors, noise) ->
the stability gate on the loop that runs (hold-out and corners, both alpha readings) ->
gains.json, metrics.json, report.md (:func:`tuner.tuning.report.spec_report`), figures.

Exit 4 and no gains file when no gains meet the spec on the tuning scenarios (the report
names the binding limit and the best value reached for each) or when no result passes the
stability gate; the report and metrics are then ``failed-report.md`` and
``failed-metrics.json`` (:func:`tuner.tuning.shipping.run_file`).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tuner.control.baselines import lqr_law
from tuner.control.linear_law import LinearLaw
from tuner.plots.common import plot_spec_envelope
from tuner.progress import counting
from tuner.sim.metrics import METRIC_NAMES
from tuner.sim.sampled_loop import (
    discretise,
    discretise_sets,
    nominal_scenario,
    simulate_sampled,
    stability_check,
)
from tuner.tuning import shipping
from tuner.tuning.config import TuneConfig
from tuner.tuning.hifi_check import HIFI_MODES, hifi_spec_rows
from tuner.tuning.margin_terms import margin_record
from tuner.tuning.report import binding_summary, family_limits, lead_table, spec_report
from tuner.tuning.spec_search import SpecTuneResult, tune_to_spec
from tuner.tuning.spec_tuning import releasing_shared_plants, shared_plants, spec_check
from tuner.tuning.specification import spec_summary

if TYPE_CHECKING:
    from tuner.sim.sampled_loop import LoopRecords

__all__ = ["run_spec_job"]

Progress = Callable[[str], None]


# --------------------------------------------------------------------------- tuning
def _announce(cfg: TuneConfig, sets: dict[str, list], progress: Progress) -> None:
    """The two progress lines that open the job: the spec and the scenario sets."""
    spec = cfg.specification
    progress(
        f"tune: specification: overshoot <= {spec.overshoot_pct_max:g} %, peak deflection <= "
        f"{spec.peak_alpha_deg_max:g} deg (gauge and true), settling in the {spec.band:.0%} "
        f"band held {spec.settle_hold_s:g} s"
        + (f" within {spec.settling_s_max:g} s" if math.isfinite(spec.settling_s_max) else "")
        + f", steps {', '.join(f'{s:g}' for s in spec.steps_deg)} deg, clamp "
        f"{cfg.spec.v_max:g} V; minimise the {cfg.aggregate} settling time"
    )
    progress(
        f"tune: {len(sets['tuning'])} scenarios (seed {cfg.seed}), exchange pool "
        f"{len(sets['pool'])} (seed {cfg.exchange_seed}), hold-out {len(sets['holdout'])} "
        f"(seed {cfg.holdout_seed}), {len(sets['corners'])} box corners; mode {cfg.mode}, "
        f"on the {cfg.loop.label}"
    )


def _tune_families(
    cfg: TuneConfig, sets: dict[str, list], gate_plants: dict[str, Any], progress: Progress
) -> dict[str, SpecTuneResult]:
    """:func:`tune_to_spec` for each family, from the LQR gains (stable on the loop) and the
    study's start; a later family starts also from an earlier one's result, on the earlier
    one's exchanged tuning set."""
    lqr_K = lqr_law(cfg.nominal).K
    results: dict[str, SpecTuneResult] = {}
    with counting(progress, len(cfg.families), "tune: families") as advance:
        for fam in cfg.families:
            done = [r for r in results.values() if r.best is not None and r.best.met]
            results[fam] = tune_to_spec(
                cfg,
                done[0].problem.scenarios if done else sets["tuning"],
                sets["pool"],
                friction=fam,
                start_K=[r.best.K for r in done] + [lqr_K],
                corners=sets["corners"],
                corner_plants=gate_plants.get("corners"),
                stability_extra=done[0].problem.stability_extra if done else [],
                progress=progress,
            )
            advance()
    return results


def _choose(results: dict[str, SpecTuneResult]) -> str | None:
    """The family whose result meets the spec with the shortest worst settling (tuning set
    and pool); None when none meets it."""
    best, best_t = None, math.inf
    for fam, r in results.items():
        if r.best is None or not r.best.met:
            continue
        t = r.best.worst_settling_s
        if r.pool is not None:
            t = max(t, r.pool["worst"]["settling_time_s"])
        if t < best_t - 1e-9:
            best, best_t = fam, t
    return best


# --------------------------------------------------------------------------- evaluation
def _laws(cfg: TuneConfig, results: dict[str, SpecTuneResult]) -> dict[str, LinearLaw]:
    """The tuned law of each family with a result, the paper's gains and LQR."""
    tuned = {
        f"tuned ({fam})": (r.best.gains, fam)
        for fam, r in results.items()
        if r.best is not None and r.best.gains is not None
    }
    return shipping.laws(cfg, tuned, last=("paper eps=30", "LQR"))


def _order(results: dict[str, SpecTuneResult], chosen: str | None) -> list[str]:
    """The families that may ship, in order: the chosen one, then the others that met the
    spec."""
    order = [chosen] if chosen else []
    return order + [
        f for f in results if f != chosen and results[f].best is not None and results[f].best.met
    ]


def _gate(
    results: dict[str, SpecTuneResult], chosen: str | None, table: dict, progress: Progress
) -> tuple[str | None, list[str]]:
    """The family that ships: the chosen one, else another that met the spec, if stable on
    the loop that runs and, when the spec asks for margins, meeting them on the hold-out
    set, the box corners and the worst-case search (``table[key]["margins"]``)."""
    order = _order(results, chosen)
    notes: list[str] = []
    keep = []
    for f in order:
        rec = table[f"tuned ({f})"].get("margins")
        if rec is not None and rec["verdict"] != "pass":
            notes.append(f"the {f} result breaks the margins: " + "; ".join(rec["violations"]))
            progress(f"tune: {notes[-1]}")
        else:
            keep.append(f)
    passed, more = shipping.stability_gate(
        [(f, f"tuned ({f})") for f in keep], table, keep[0] if keep else chosen, progress
    )
    if passed is not None and passed != chosen and notes and not more:
        more = [f"shipping the {passed} result instead, which passes"]
        progress(f"tune: {more[0]}")
    return passed, notes + more


def _margins(
    cfg: TuneConfig,
    laws: dict[str, LinearLaw],
    order: list[str],
    gate_plants: dict[str, Any],
    table: dict[str, dict[str, Any]],
    progress: Progress,
) -> None:
    """The margins (:func:`tuner.tuning.margin_terms.margin_record`, both readings) into
    ``table[name]["margins"]``: of the tuned families in ``order`` on the hold-out set, the
    box corners and the worst-case search, until one meets them (the others are not
    shipped, so not checked); of the paper's gains and LQR (references for the report) on
    the hold-out set."""
    spec = cfg.specification
    if spec.disk_margin_min <= 0 and spec.delay_margin_s_min <= 0:
        return  # the study asks for no margins
    progress(
        "tune: stability margins (disk, delay) on the hold-out set, the box corners and a "
        "worst-case search"
    )
    for fam in order:
        rec = margin_record(laws[f"tuned ({fam})"].K, cfg, gate_plants, search=True)
        table[f"tuned ({fam})"]["margins"] = rec
        if rec["verdict"] == "pass":
            break
    held = {k: v for k, v in gate_plants.items() if k == "holdout"}
    for name in ("paper eps=30", "LQR"):
        if held:
            table[name]["margins"] = margin_record(laws[name].K, cfg, held, search=False)


def _check_shown(
    cfg: TuneConfig,
    laws: dict[str, LinearLaw],
    table: dict[str, dict[str, Any]],
    shown: list[str],
    set_plants: dict[str, Any],
    progress: Progress,
    plotted: tuple[str, ...] = (),
) -> dict[str, LoopRecords]:
    """Exact spec metrics of the ``shown`` laws on the tuning and hold-out sets, then on the
    high-fidelity loop, into ``table``; returns the largest-step records of the ``plotted``
    laws on the envelope figure's set (:func:`_envelope_set`), simulated once for both."""
    progress("tune: exact spec metrics (exact clamp, every step) on the tuning and hold-out sets")
    figure_set = _envelope_set(set_plants)
    step = float(cfg.specification.steps_rad[0])
    records: dict[str, LoopRecords] = {}
    for name in shown:
        for set_name, pl in set_plants.items():
            rec = None
            if name in plotted and set_name == figure_set:
                rec = simulate_sampled(
                    laws[name].K, pl, theta_d=step, duration=cfg.spec.duration, v_max=cfg.spec.v_max
                )
                records[name] = rec
            table[name][set_name] = spec_check(laws[name].K, pl, cfg, largest=rec)
    progress(
        f"tune: high-fidelity check ({HIFI_MODES} modes, quantised sensors, noise): nominal + "
        f"{cfg.hifi_samples} samples at each step"
    )
    hifi = hifi_spec_rows(
        {k: laws[k].K for k in shown}, cfg, cfg.hifi_samples, cfg.holdout_seed + 1
    )
    for name, rows in hifi.items():
        table[name]["high_fidelity"] = spec_summary(rows, cfg.specification)
    return records


def _envelope_set(set_plants: dict[str, Any]) -> str:
    """The set envelope.png shows: the hold-out set (the tuning set when there is none)."""
    return "holdout" if "holdout" in set_plants else "tuning"


# --------------------------------------------------------------------------- the job
@releasing_shared_plants
def run_spec_job(
    cfg: TuneConfig, out: Path, progress: Progress = lambda _: None
) -> shipping.TuneOutcome:
    """Run the spec-driven tune into ``out`` (module docstring)."""
    t_start = time.perf_counter()
    sets = cfg.scenario_sets()
    _announce(cfg, sets, progress)
    gate_plants = discretise_sets(
        cfg.loop, {"holdout": sets["holdout"], "corners": sets["corners"]}
    )
    results = _tune_families(cfg, sets, gate_plants, progress)
    chosen = _choose(results)

    laws = _laws(cfg, results)
    final_tuning = results[chosen].problem.scenarios if chosen else sets["tuning"]
    # the final problem's own plants (shared_plants): its exact check is not repeated
    set_plants = {"tuning": shared_plants(final_tuning, cfg.loop)} if final_tuning else {}
    if sets["holdout"]:  # discretised once, for the gate: the loop's own reading
        set_plants["holdout"] = gate_plants["holdout"][cfg.loop.alpha_source]
    table: dict[str, dict[str, Any]] = {
        name: {
            "label": law.label,
            "K": law.K.tolist(),
            "loop_check": stability_check(law.K, cfg.loop, gate_plants).record(),
        }
        for name, law in laws.items()
    }
    _margins(cfg, laws, _order(results, chosen), gate_plants, table, progress)
    shipped, gate_notes = _gate(results, chosen, table, progress)
    # exact spec metrics of what ships and of the references
    shown = ([f"tuned ({shipped})"] if shipped else []) + ["paper eps=30", "LQR"]
    plotted = (f"tuned ({shipped})", "paper eps=30") if shipped else ("paper eps=30",)
    held = _check_shown(cfg, laws, table, shown, set_plants, progress, plotted)

    written, kept = shipping.ship(
        out,
        cfg,
        _candidate(cfg, results[shipped], laws, table) if shipped else None,
        judge=_judge(cfg, set_plants, table, shipped),
        refusal="the tuner found no gains that meet the specification"
        if chosen is None
        else "no result passes the stability gate",
        progress=progress,
    )
    shipment = shipping.Shipment(shipped, gate_notes, written, kept)
    if set_plants:
        _figures(out, cfg, _figure_laws(out, results, laws, chosen, shipment), set_plants, held)
    elapsed = time.perf_counter() - t_start
    metrics_doc = {
        "objective": "spec",
        "model": cfg.loop.label,
        "spec": cfg.specification.to_dict(),
        "aggregate": cfg.aggregate,
        "chosen_family": chosen,
        "shipped_family": shipped,
        "gate": gate_notes,
        "families": {
            fam: _family_dict(r, family_limits(cfg, fam, r, table)) for fam, r in results.items()
        },
        "comparison": table,
        "time_s": elapsed,
    }
    failed = shipped is None
    report = spec_report(
        cfg,
        results,
        table,
        shipment,
        chosen=chosen,
        n_holdout=len(sets["holdout"]),
        n_pool=len(sets["pool"]),
        elapsed=elapsed,
    )
    shipping.write_run(out, failed=failed, metrics=metrics_doc, report=report)
    return shipping.outcome(out, shipment, _summary(cfg, results, table, chosen, shipment))


# --------------------------------------------------------------------------- outputs
def _judge(
    cfg: TuneConfig,
    set_plants: dict[str, Any],
    table: dict[str, dict[str, Any]],
    shipped: str | None,
) -> shipping.Judge:
    """The folder's gains are at least as good when they meet the spec on these tuning
    scenarios with a worst settling time not longer than the new result's."""

    def judge(old: Any) -> tuple[bool, str]:
        new_t = table[f"tuned ({shipped})"]["tuning"]["worst"]["settling_time_s"]
        s = spec_check(old.K, set_plants["tuning"], cfg)
        t = s["worst"]["settling_time_s"]
        if s["met"] and t <= new_t:
            return True, (
                f"kept the existing {shipping.GAINS_FILE}: it meets the spec on these scenarios "
                f"with worst settling {t:.3f} s, not slower than the new result's {new_t:.3f} s"
            )
        return False, ""

    return judge


def _nominal_record(cfg: TuneConfig, K: Any) -> LoopRecords:
    """The shipped law's record on the nominal plant at the largest step (the rig's first run)."""
    return simulate_sampled(
        K,
        discretise([nominal_scenario(cfg.nominal)], cfg.loop),
        theta_d=float(cfg.specification.steps_rad[0]),
        duration=cfg.spec.duration,
        v_max=cfg.spec.v_max,
    )


def _candidate(
    cfg: TuneConfig,
    res: SpecTuneResult,
    laws: dict[str, LinearLaw],
    table: dict[str, dict[str, Any]],
) -> shipping.Candidate:
    """The gains file's content for ``res``, the family that ships."""
    spec = cfg.specification
    key = f"tuned ({res.friction})"
    nominal_rec = _nominal_record(cfg, laws[key].K)
    nominal_row = nominal_rec.metrics_rows(band=spec.band, settle_hold_s=spec.settle_hold_s)[0]
    metrics_block = {
        "spec": spec.to_dict(),
        "model": cfg.loop.label,
        # exact metrics of the largest step on the nominal plant (the rig's first run)
        "nominal": dict(zip(METRIC_NAMES, nominal_row.tolist(), strict=True)),
        "robust": {
            k: table[key][k] for k in ("tuning", "holdout", "high_fidelity") if k in table[key]
        },
    }
    return shipping.Candidate(
        gains=res.best.gains,
        friction=res.friction,
        metrics=metrics_block,
        solver_status=res.best.status,
        validation={**table[key]["loop_check"], **_margin_block(table[key])},
    )


def _margin_block(entry: dict[str, Any]) -> dict[str, Any]:
    """The validation record's ``margins`` (none when the study asks for none)."""
    rec = entry.get("margins")
    if rec is None:
        return {}
    return {"margins": {k: v for k, v in rec.items() if k != "violations"}}


def _summary(
    cfg: TuneConfig,
    results: dict[str, SpecTuneResult],
    table: dict[str, dict[str, Any]],
    chosen: str | None,
    shipment: shipping.Shipment,
) -> str:
    """The lead table when gains ship; else the reason, with the binding limits."""
    if shipment.name is not None:
        return lead_table(cfg, table, f"tuned ({shipment.name})")
    fam = chosen or next(iter(results))
    main = results[fam]
    reason = (
        "the tuner found no gains that meet the specification: " + "; ".join(main.diagnosis)
        if chosen is None
        else "no result is stable with the required margins on the loop that runs: "
        + "; ".join(shipment.notes)
    )
    binding = binding_summary(family_limits(cfg, fam, main, table))
    if binding:
        reason += f"; binding ({fam}): {binding}"
    return reason


def _family_dict(r: SpecTuneResult, limits: list[dict[str, Any]]) -> dict[str, Any]:
    """One family's result for metrics.json: the best solve, the pool, the exchange, every
    limit with the value reached and the bound (``limits``, :func:`report.limit_rows`),
    every solve."""
    b = r.best
    return {
        "structure": r.structure,
        "met": r.met,
        "gains": b.gains.to_dict() if b is not None and b.gains is not None else None,
        "K": b.K.tolist() if b is not None else None,
        "worst_settling_s": b.worst_settling_s if b is not None else None,
        "tuning_scenarios": len(r.problem.scenarios),
        "pool": r.pool,
        "exchange": r.exchange,
        "diagnosis": r.diagnosis,
        "limits": limits,
        "time_s": r.time_s,
        "solves": [
            {
                "status": s.status,
                "success": s.success,
                "iterations": s.iterations,
                "evaluations": s.evaluations,
                "time_s": s.time_s,
                "smooth_value": s.value,
                "exact_worst_settling_s": s.worst_settling_s,
                "met": s.met,
            }
            for s in r.solves
        ],
    }


def _figure_laws(
    out: Path,
    results: dict[str, SpecTuneResult],
    laws: dict[str, LinearLaw],
    chosen: str | None,
    shipment: shipping.Shipment,
) -> shipping.FigureLaws:
    """:func:`tuner.tuning.shipping.figure_laws` of the family that ships (a failed run: the
    chosen one, else the first with a result); the note says when another family ships
    than the chosen one."""
    shipped = shipment.name
    fam = shipped or chosen or next((f for f in results if f"tuned ({f})" in laws), None)
    note = ""
    if chosen is not None and shipped is not None and chosen != shipped:
        note = f"the {chosen} family failed the stability gate; the {shipped} family ships"
    return shipping.figure_laws(out, f"tuned ({fam})" if fam else None, laws, shipment, note)


def _figures(
    out: Path,
    cfg: TuneConfig,
    shown: shipping.FigureLaws,
    set_plants: dict[str, Any],
    held: dict[str, LoopRecords],
) -> None:
    """envelope.png (the largest step on the envelope set, :func:`_envelope_set`; ``held``:
    records already simulated there, by table key) and response_nominal.png (the nominal
    plant, largest step) of the ``shown`` laws (:func:`tuner.tuning.shipping.write_figures`)."""
    spec = cfg.specification
    step = float(spec.steps_rad[0])
    set_name = _envelope_set(set_plants)
    pl = set_plants[set_name]

    def records(key: str | None, K: np.ndarray) -> LoopRecords:
        if key in held:
            return held[key]
        return simulate_sampled(
            K, pl, theta_d=step, duration=cfg.spec.duration, v_max=cfg.spec.v_max
        )

    where = "hold-out" if set_name == "holdout" else "tuning"
    head = f"{math.degrees(step):g} deg step"
    shipping.write_figures(
        out,
        shown,
        functools.partial(
            plot_spec_envelope,
            peak_alpha_deg_max=spec.peak_alpha_deg_max,
            overshoot_pct_max=spec.overshoot_pct_max,
            band=spec.band,
        ),
        records=records,
        nominal=lambda K: _nominal_record(cfg, K),
        titles=(
            f"{head}, {pl.size} {where} scenarios, {cfg.loop.label}",
            f"{head}, nominal plant, {cfg.loop.label}",
        ),
    )
