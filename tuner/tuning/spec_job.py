"""The ``cltune tune`` job with ``objective = "spec"``: tune to the specification, check, ship.

Data flow: config -> tuning scenarios, an exchange pool, a fresh hold-out set, the box
corners -> :func:`tuner.tuning.spec_tuning.tune_to_spec` for each friction family of the CL law
(``spec.families``; the second starts from the first's result and tuning set) -> the better
family that meets the spec -> exact spec metrics (exact clamp, every step size) of it, the
paper's gains and the LQR baseline on the tuning and hold-out sets, and on the
high-fidelity loop (:mod:`plant.hifi_sim`: more modes, quantised sensors, noise) -> the
stability gate on the loop that runs (hold-out and corners, both alpha readings) ->
gains.json, metrics.json, report.md, figures.

Exit 4 and no gains file when no gains meet the spec on the tuning scenarios (the report
names the binding limit and the best value reached for each) or when no result passes the
stability gate.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import atomic_write_json, atomic_write_text
from plant.errors import GainsFileError
from plant.hifi_sim import HifiSpec
from tuner.analysis.high_fidelity import _case_spec
from tuner.analysis.montecarlo import iid_unit_samples
from tuner.control.baselines import lqr_law
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import load_gains_file, provenance, write_gains_file
from tuner.control.linear_law import LinearLaw
from tuner.plots.common import plot_spec_envelope, save_figure
from tuner.sim.hifi_loop import simulate_high_fidelity
from tuner.sim.metrics import METRIC_NAMES, step_metrics
from tuner.sim.sampled_loop import (
    discretise,
    discretise_sets,
    nominal_scenario,
    simulate_sampled,
    stability_check,
)
from tuner.tuning.config import TuneConfig
from tuner.tuning.job import EXIT_NOT_CONVERGED, TuneOutcome, _loop_check_markdown
from tuner.tuning.spec_tuning import SpecTuneResult, spec_check, tune_to_spec
from tuner.tuning.specification import SPEC_COLUMNS, spec_summary

__all__ = ["HIFI_MODES", "hifi_spec_rows", "run_spec_job"]

Progress = Callable[[str], None]

HIFI_MODES = 5
"""Link modes of the high-fidelity check (the tuning loop has ``loop.n_modes`` = 3)."""


# --------------------------------------------------------------------------- high fidelity
def _hifi_case(args: tuple) -> list[float]:
    K, params, hs, step, duration, v_max, band, hold = args
    r = simulate_high_fidelity(
        K, hs.plant_params(params), theta_d=step, duration=duration, v_max=v_max, spec=hs
    )
    m = step_metrics(
        r.t,
        r.tip,
        r.theta_d,
        alpha=r.alpha,
        v_cmd=r.v_cmd,
        v_max=r.v_max,
        band=band,
        settle_hold_s=hold,
    )
    with np.errstate(invalid="ignore"):
        read = float(np.degrees(np.max(np.abs(r.alpha_meas))))
    return [
        m.settling_time_s,
        m.overshoot_pct,
        m.peak_tip_deflection_deg,
        read if math.isfinite(read) else math.inf,
        m.peak_command_V,
    ]


def hifi_cases(cfg: TuneConfig, samples: int, seed: int) -> list[tuple[Any, HifiSpec]]:
    """Nominal + ``samples`` iid box samples as (parameters, HifiSpec) of the high-fidelity
    loop: :data:`HIFI_MODES` modes, the loop's rate, filters and gauge, 4096-count encoder,
    12-bit gauge ADC with noise, each sample's modal damping and gauge calibration error."""
    base = HifiSpec(
        n_modes=HIFI_MODES,
        rate_hz=cfg.loop.rate_hz,
        delay_samples=cfg.loop.delay_samples,
        filter_cutoff=2 * math.pi * cfg.loop.filter_cutoff_hz,
        filter_damping=cfg.loop.filter_damping,
        gauge_position=cfg.loop.gauge_position,
        stiffness_match=cfg.loop.stiffness_match,
    )
    # each case as `cltune validate --fidelity high` builds it (its noise seed, the
    # sample's modal damping and gauge calibration error)
    varied = {iv.name for iv in cfg.box.intervals}
    cases = [(cfg.nominal, _case_spec(base, None, varied, 0))]
    if samples:
        scen = cfg.box.scenarios_at_unit(iid_unit_samples(cfg.box.dimension, samples, seed))
        cases += [(s.params, _case_spec(base, s, varied, i + 1)) for i, s in enumerate(scen)]
    return cases


def hifi_spec_rows(
    laws: dict[str, np.ndarray],
    cfg: TuneConfig,
    samples: int,
    seed: int,
    workers: int = 2,
) -> dict[str, np.ndarray]:
    """Spec rows (:data:`tuner.tuning.specification.SPEC_COLUMNS`) of each law's K on the
    high-fidelity loop, every case of :func:`hifi_cases` at every step size (two processes)."""
    spec = cfg.specification
    cases = hifi_cases(cfg, samples, seed)
    jobs, keys = [], []
    for name, K in laws.items():
        for step in spec.steps_rad:
            for params, hs in cases:
                jobs.append(
                    (
                        np.asarray(K),
                        params,
                        hs,
                        float(step),
                        cfg.spec.duration,
                        cfg.spec.v_max,
                        spec.band,
                        spec.settle_hold_s,
                    )
                )
                keys.append(name)
    if workers > 1 and len(jobs) > 4:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            rows = list(pool.map(_hifi_case, jobs, chunksize=max(1, len(jobs) // (4 * workers))))
    else:
        rows = [_hifi_case(j) for j in jobs]
    out: dict[str, list] = {name: [] for name in laws}
    for k, r in zip(keys, rows, strict=True):
        out[k].append(r)
    return {k: np.array(v) for k, v in out.items()}


# --------------------------------------------------------------------------- the job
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


def _existing_is_better(path: Path, cfg: TuneConfig, plants: Any, new_t: float) -> tuple[bool, str]:
    """Whether ``path`` holds gains that meet the spec on these scenarios at least as fast."""
    if not path.exists():
        return False, ""
    try:
        old = load_gains_file(path, require_validation=False)
    except GainsFileError:
        return False, ""
    s = spec_check(old.K, plants, cfg)
    t = s["worst"]["settling_time_s"]
    if s["met"] and t <= new_t:
        return True, (
            f"kept the existing {path.name}: it meets the spec on these scenarios with worst "
            f"settling {t:.3f} s, not slower than the new result's {new_t:.3f} s"
        )
    return False, ""


def run_spec_job(cfg: TuneConfig, out: Path, progress: Progress = lambda _: None) -> Any:
    """Run the spec-driven tune into ``out`` (module docstring); returns a TuneOutcome."""

    t_start = time.perf_counter()
    spec = cfg.specification
    sets = cfg.scenario_sets()
    scenarios, pool, holdout, corners = (sets[k] for k in ("tuning", "pool", "holdout", "corners"))
    progress(
        f"tune: specification: overshoot <= {spec.overshoot_pct_max:g} %, peak deflection <= "
        f"{spec.peak_alpha_deg_max:g} deg (gauge and true), settling in the {spec.band:.0%} "
        f"band held {spec.settle_hold_s:g} s"
        + (f" within {spec.settling_s_max:g} s" if math.isfinite(spec.settling_s_max) else "")
        + f", steps {', '.join(f'{s:g}' for s in spec.steps_deg)} deg, clamp "
        f"{cfg.spec.v_max:g} V; minimise the {cfg.aggregate} settling time"
    )
    progress(
        f"tune: {len(scenarios)} scenarios (seed {cfg.seed}), exchange pool {len(pool)} (seed "
        f"{cfg.exchange_seed}), hold-out {len(holdout)} (seed {cfg.holdout_seed}), "
        f"{len(corners)} box corners; mode {cfg.mode}, on the {cfg.loop.label}"
    )
    lqr = lqr_law(cfg.nominal)
    gate_plants = discretise_sets(cfg.loop, {"holdout": holdout, "corners": corners})
    results: dict[str, SpecTuneResult] = {}
    for fam in cfg.families:
        done = [r for r in results.values() if r.best is not None and r.best.met]
        # a later family starts from an earlier one's result and exchanged tuning set
        start_K = [r.best.K for r in done] + [lqr.K]
        base = done[0].problem.scenarios if done else scenarios
        extra = done[0].problem.stability_extra if done else []
        results[fam] = tune_to_spec(
            cfg,
            base,
            pool,
            friction=fam,
            start_K=start_K,
            corners=corners,
            corner_plants=gate_plants.get("corners"),
            stability_extra=extra,
            progress=progress,
        )
    chosen = _choose(results)

    # ------------------------------------------------------------------ exact evaluation
    p = cfg.nominal
    laws: dict[str, LinearLaw] = {}
    for fam, r in results.items():
        if r.best is not None and r.best.gains is not None:
            laws[f"tuned ({fam})"] = cl_law(r.best.gains, p, fam)
    laws["paper eps=30"] = cl_law(cfg.start.replace(epsilon=30.0, c0=0.2), p, cfg.friction)
    laws["LQR"] = lqr
    final_tuning = results[chosen].problem.scenarios if chosen else scenarios
    sets = {"tuning": final_tuning, "holdout": holdout}
    set_plants = {k: discretise(v, cfg.loop) for k, v in sets.items() if v}
    table: dict[str, dict[str, Any]] = {
        name: {
            "label": law.label,
            "K": law.K.tolist(),
            "loop_check": stability_check(law.K, cfg.loop, gate_plants).record(),
        }
        for name, law in laws.items()
    }
    # ------------------------------------------------------------------ the gate
    order = [chosen] if chosen else []
    order += [
        f for f in results if f != chosen and results[f].best is not None and results[f].best.met
    ]
    shipped: str | None = None
    gate_notes: list[str] = []
    for fam in order:
        check = table[f"tuned ({fam})"]["loop_check"]
        if check["verdict"] == "pass":
            shipped = fam
            break
        gate_notes.append(f"the {fam} result fails on the {check['model']}: {check['reason']}")
    if shipped and shipped != chosen:
        gate_notes.append(f"shipping the {shipped} result instead, which passes")
    for line in gate_notes:
        progress(f"tune: {line}")
    # exact spec metrics of what ships and of the references, on tuning and hold-out sets
    shown = ([f"tuned ({shipped})"] if shipped else []) + ["paper eps=30", "LQR"]
    progress("tune: exact spec metrics (exact clamp, every step) on the tuning and hold-out sets")
    for name in shown:
        for set_name, pl in set_plants.items():
            table[name][set_name] = spec_check(laws[name].K, pl, cfg)

    # ------------------------------------------------------------------ high fidelity
    progress(
        f"tune: high-fidelity check ({HIFI_MODES} modes, quantised sensors, noise): nominal + "
        f"{cfg.hifi_samples} samples at each step"
    )
    hifi = hifi_spec_rows(
        {k: laws[k].K for k in shown}, cfg, cfg.hifi_samples, cfg.holdout_seed + 1
    )
    for name, rows in hifi.items():
        table[name]["high_fidelity"] = spec_summary(rows, spec)

    # ------------------------------------------------------------------ outputs
    out.mkdir(parents=True, exist_ok=True)
    gains_path = out / "gains.json"
    gains_written, note = False, ""
    if shipped:
        key = f"tuned ({shipped})"
        res = results[shipped]
        new_t = table[key]["tuning"]["worst"]["settling_time_s"]
        better, note = _existing_is_better(gains_path, cfg, set_plants["tuning"], new_t)
        nominal_rec = simulate_sampled(
            laws[key].K,
            discretise([nominal_scenario(p)], cfg.loop),
            theta_d=float(spec.steps_rad[0]),
            duration=cfg.spec.duration,
            v_max=cfg.spec.v_max,
        )
        metrics_block = {
            "spec": spec.to_dict(),
            "model": cfg.loop.label,
            # exact metrics of the largest step on the nominal plant (the rig's first run)
            "nominal": dict(
                zip(
                    METRIC_NAMES,
                    nominal_rec.metrics_rows(band=spec.band, settle_hold_s=spec.settle_hold_s)[
                        0
                    ].tolist(),
                    strict=True,
                )
            ),
            "robust": {
                k: table[key][k] for k in ("tuning", "holdout", "high_fidelity") if k in table[key]
            },
        }
        prov = provenance(
            config={"document": cfg.document, "box": cfg.box.to_spec()},
            seed=cfg.seed,
            solver_status=res.best.status,
        )
        target = out / "gains.new.json" if better else gains_path
        write_gains_file(
            target,
            res.best.gains,
            p,
            friction=shipped,
            voltage_limit_V=cfg.spec.v_max,
            metrics=metrics_block,
            prov=prov,
            validation=table[key]["loop_check"],
        )
        gains_written = not better
        if better:
            progress(f"tune: {note}; the new gains are in {target.name}")
        _figures(out, cfg, laws, key, set_plants, nominal_rec)
    elif chosen is None:
        progress(
            "tune: FAILED: the tuner found no gains that meet the specification; no gains "
            "file written"
        )
    else:
        progress("tune: FAILED: no result passes the stability gate; no gains file written")

    elapsed = time.perf_counter() - t_start
    metrics_doc = {
        "objective": "spec",
        "model": cfg.loop.label,
        "spec": spec.to_dict(),
        "aggregate": cfg.aggregate,
        "chosen_family": chosen,
        "shipped_family": shipped,
        "gate": gate_notes,
        "families": {fam: _family_dict(r) for fam, r in results.items()},
        "comparison": table,
        "time_s": elapsed,
    }
    atomic_write_json(out / "metrics.json", metrics_doc)
    report = _report(
        cfg,
        results,
        table,
        chosen,
        shipped,
        gains_written,
        note,
        gate_notes,
        len(holdout),
        len(pool),
        elapsed,
    )
    atomic_write_text(out / "report.md", report)
    main = results[shipped or chosen or next(iter(results))]
    if shipped is None:
        reason = (
            "the tuner found no gains that meet the specification: " + "; ".join(main.diagnosis)
            if chosen is None
            else "no result is stable on the loop that runs: " + "; ".join(gate_notes)
        )
        return TuneOutcome(
            out=out, exit_code=EXIT_NOT_CONVERGED, result=None, gains_written=False, summary=reason
        )
    return TuneOutcome(
        out=out,
        exit_code=0,
        result=None,
        gains_written=gains_written,
        summary=_lead_table(cfg, table, f"tuned ({shipped})"),
    )


def _family_dict(r: SpecTuneResult) -> dict[str, Any]:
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


def _cell(summary: dict[str, Any] | None, col: str, digits: int) -> str:
    if summary is None:
        return "—"
    w, m = summary["worst"][col], summary["median"][col]

    def f(v: float) -> str:
        return f"{v:.{digits}f}" if math.isfinite(v) else "not settled"

    return f"{f(w)} ({f(m)})"


def _lead_table(cfg: TuneConfig, table: dict[str, Any], tuned: str) -> str:
    """Spec, then worst (median) of the tuned gains on tuning / hold-out / high fidelity,
    and of the paper's gains and LQR on hold-out / high fidelity."""
    spec = cfg.specification
    cols = [
        (tuned, "tuning"),
        (tuned, "holdout"),
        (tuned, "high_fidelity"),
        ("paper eps=30", "holdout"),
        ("paper eps=30", "high_fidelity"),
        ("LQR", "holdout"),
        ("LQR", "high_fidelity"),
    ]
    names = {"tuning": "tuning set", "holdout": "hold-out", "high_fidelity": "high fidelity"}
    head = ["quantity", "spec"] + [f"{'tuned' if k == tuned else k} · {names[s]}" for k, s in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lim = {
        "settling_time_s": "minimise"
        if not math.isfinite(spec.settling_s_max)
        else f"≤ {spec.settling_s_max:g}",
        "overshoot_pct": f"≤ {spec.overshoot_pct_max:g}",
        "peak_alpha_deg": f"≤ {spec.peak_alpha_deg_max:g}",
        "peak_alpha_read_deg": f"≤ {spec.peak_alpha_deg_max:g}",
        "peak_command_V": f"clamped at {cfg.spec.v_max:g}",
    }
    label = {
        "settling_time_s": "settling time [s]",
        "overshoot_pct": "overshoot [%]",
        "peak_alpha_deg": "peak deflection, true [deg]",
        "peak_alpha_read_deg": "peak deflection, gauge [deg]",
        "peak_command_V": "peak command [V]",
    }
    digits = {
        "settling_time_s": 3,
        "overshoot_pct": 2,
        "peak_alpha_deg": 2,
        "peak_alpha_read_deg": 2,
        "peak_command_V": 2,
    }
    for c in SPEC_COLUMNS:
        cells = [_cell(table.get(k, {}).get(s), c, digits[c]) for k, s in cols]
        lines.append(f"| {label[c]} | {lim[c]} | " + " | ".join(cells) + " |")
    settled = []
    for k, s in cols:
        sm = table.get(k, {}).get(s)
        settled.append("—" if sm is None else f"{100 * sm['settled_fraction']:.1f} %")
    lines.append("| settled | 100 % | " + " | ".join(settled) + " |")
    verdict = []
    for k, s in cols:
        sm = table.get(k, {}).get(s)
        verdict.append("—" if sm is None else ("**met**" if sm["met"] else "not met"))
    lines.append("| spec | | " + " | ".join(verdict) + " |")
    return (
        "\n".join(lines)
        + "\n\nCells: worst (median) over the records (every scenario at every step size)."
    )


def _report(
    cfg: TuneConfig,
    results: dict[str, SpecTuneResult],
    table: dict[str, Any],
    chosen: str | None,
    shipped: str | None,
    gains_written: bool,
    note: str,
    gate_notes: list[str],
    n_holdout: int,
    n_pool: int,
    elapsed: float,
) -> str:
    spec = cfg.specification
    lines = [f"# cltune tune report (specification, {cfg.aggregate} settling time)", ""]
    if shipped:
        lines += [_lead_table(cfg, table, f"tuned ({shipped})"), ""]
        if gains_written:
            lines.append(f"**use these gains: gains.json** (CL law, friction `{shipped}`).")
        else:
            lines.append(f"gains.json NOT replaced: {note}; the new gains are in gains.new.json.")
    elif chosen is None:
        lines.append(
            "**The tuner found no gains that meet the specification. No gains file was "
            "written.** For each limit, the best value the tuner reached with the others "
            "held (SLSQP is a local solver: these are the values it reached, not proven "
            "limits):"
        )
        lines.append("")
        for fam, r in results.items():
            for d in r.diagnosis:
                lines.append(f"- {fam}: {d}")
    else:
        lines.append("**No result passes the stability gate. No gains file was written.**")
    lines += [
        "",
        f"Tuned and checked on the **{cfg.loop.label}**; steps "
        f"{', '.join(f'{s:g}' for s in spec.steps_deg)} deg, clamp ±{cfg.spec.v_max:g} V, "
        f"records {cfg.spec.duration:g} s (the optimiser's {spec.horizon_s:g} s). Tuning set: "
        f"{cfg.scenarios} samples (seed {cfg.seed}) plus the pool scenarios exchanged in; "
        f"exchange pool {n_pool} (seed {cfg.exchange_seed}); hold-out {n_holdout} fresh "
        f"samples (seed {cfg.holdout_seed}), never used in tuning; high fidelity: "
        f"{HIFI_MODES}-mode loop with quantised sensors and noise, nominal + "
        f"{cfg.hifi_samples} samples. Total time {elapsed:.1f} s.",
        "",
        "Every number is an exact metric (exact clamp; settled = inside the band and held "
        f"{spec.settle_hold_s:g} s before the record ends). The optimiser minimises a target "
        "time T with smooth constraints that imply the exact ones (docs/tuning.md).",
        "",
        "## Families of the CL law",
        "",
    ]
    for fam, r in results.items():
        b = r.best
        if b is None:
            lines.append(f"- **{fam}**: no stable start")
            continue
        g = ", ".join(f"{k}={v:.6g}" for k, v in b.gains.to_dict().items()) if b.gains else "-"
        pool = r.pool
        ptxt = (
            f"; pool worst settling {pool['worst']['settling_time_s']:.3f} s, spec "
            f"{'met' if pool['met'] else 'NOT met: ' + '; '.join(pool['violations'])}"
            if pool
            else ""
        )
        lines.append(
            f"- **{fam}**{' (chosen)' if fam == chosen else ''}: spec "
            f"{'met' if b.met else 'NOT met'} on {len(r.problem.scenarios)} tuning scenarios, "
            f"exact worst settling {b.worst_settling_s:.3f} s{ptxt}; {len(r.solves)} solves, "
            f"{sum(s.iterations for s in r.solves)} SLSQP iterations, {r.time_s:.1f} s; "
            f"gains {g}; K = [{', '.join(f'{k:.5g}' for k in b.K)}]"
        )
        for e in r.exchange:
            lines.append(f"  - exchange {e}")
    lines += ["", "## Which gains ship", ""]
    lines.append(
        "Gains ship only if they meet the spec on the tuning scenarios and the loop that runs "
        "is stable (spectral radius < 1) for every hold-out scenario and box corner, with alpha "
        "read by the gauge and by the true tip angle."
    )
    for n in gate_notes:
        lines.append(f"- {n}")
    lines += ["", _loop_check_markdown(table), ""]
    lines += [
        "Figures: `envelope.png` (hold-out, largest step, tuned vs LQR), `response_nominal.png`.",
        "",
    ]
    return "\n".join(lines)


def _figures(
    out: Path,
    cfg: TuneConfig,
    laws: dict[str, LinearLaw],
    key: str,
    set_plants: dict[str, Any],
    nominal: Any,
) -> None:
    """envelope.png (hold-out, largest step, tuned vs LQR) and response_nominal.png
    (``nominal``: the shipped law's records on the nominal plant at the largest step)."""
    spec = cfg.specification
    step = float(spec.steps_rad[0])
    pl = set_plants.get("holdout", set_plants["tuning"])
    groups = {
        name: simulate_sampled(
            laws[name].K, pl, theta_d=step, duration=cfg.spec.duration, v_max=cfg.spec.v_max
        )
        for name in (key, "LQR")
    }
    kw = {
        "peak_alpha_deg_max": spec.peak_alpha_deg_max,
        "overshoot_pct_max": spec.overshoot_pct_max,
        "band": spec.band,
    }
    save_figure(
        plot_spec_envelope(
            groups,
            title=f"{math.degrees(step):g} deg step, {pl.size} hold-out scenarios, "
            f"{cfg.loop.label}",
            **kw,
        ),
        out / "envelope.png",
    )
    save_figure(
        plot_spec_envelope(
            {f"{key}, {math.degrees(step):g} deg": nominal},
            title=f"nominal plant, {cfg.loop.label}",
            **kw,
        ),
        out / "response_nominal.png",
    )
