"""The ``cltune tune`` job: tune, validate on exact metrics, compare, write files and figures.

Data flow: config -> scenarios (and a fresh hold-out set) -> robust NLP (both modes) ->
exact metrics (exact clamp, the record's grid) of the tuned gains, the paper's gains and the
PFL / LQR baselines on the same scenarios -> gains.json, metrics.json, report.md, figures.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import atomic_write_json, atomic_write_text
from plant.errors import GainsFileError
from plant.uncertainty import Scenario
from tuner.control.baselines import lqr_law, pfl_law
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import load_gains_file, provenance, write_gains_file
from tuner.control.linear_law import LinearLaw
from tuner.plots.common import plot_envelope, plot_response, save_figure
from tuner.sim.closed_loop import (
    SimulationResult,
    SimulationSpec,
    max_real_part,
    simulate,
    simulate_batch,
)
from tuner.sim.metrics import METRIC_NAMES
from tuner.sim.sampled_loop import (
    discretise,
    discretise_sets,
    nominal_scenario,
    simulate_sampled,
    spectral_radius,
    stability_check,
)
from tuner.tuning.config import TuneConfig
from tuner.tuning.optimiser import TuneProblem, TuneResult, as_params, build_problem, tune

__all__ = ["EXIT_NOT_CONVERGED", "TuneOutcome", "metric_summary", "run_tune_job"]

EXIT_NOT_CONVERGED = 4
"""Exit code of ``cltune tune`` when no feasible gains were found."""

Progress = Callable[[str], None]


def metric_summary(results: list[SimulationResult]) -> dict[str, Any]:
    """Worst and mean of every exact metric over a set of records, plus the settled share."""
    return rows_summary(
        np.array([[r.metrics().to_dict()[k] for k in METRIC_NAMES] for r in results])
    )


def rows_summary(rows: np.ndarray) -> dict[str, Any]:
    """:func:`metric_summary` of metric rows (n, len(METRIC_NAMES)), plus the median."""
    rows = np.atleast_2d(np.asarray(rows, dtype=float))
    out: dict[str, Any] = {"count": int(rows.shape[0])}
    for j, key in enumerate(METRIC_NAMES):
        vals = rows[:, j]
        finite = vals[np.isfinite(vals)]
        out[key] = {
            "worst": float(np.max(vals)),
            "median": float(np.median(vals)),
            "mean": float(np.mean(finite)) if finite.size == vals.size else math.inf,
        }
    out["settled_fraction"] = float(np.mean(np.isfinite(rows[:, 0])))
    return out


@dataclass
class TuneOutcome:
    """What the job produced (also written to the output folder)."""

    out: Path
    exit_code: int
    result: TuneResult | None  # None for the spec objective (see metrics.json)
    gains_written: bool
    summary: str


def _evaluate(
    laws: dict[str, LinearLaw],
    cfg: TuneConfig,
    sets: dict[str, list[Scenario]],
    gate_plants: dict[str, Any],
    progress: Progress,
) -> dict[str, dict[str, Any]]:
    """Exact metrics of every law on the nominal plant and every scenario set, on the
    tuning model (``cfg.loop_model``), and every law's stability on the loop that runs."""
    table: dict[str, dict[str, Any]] = {}
    sampled = cfg.loop_model == "sampled"
    plants = {name: discretise(sc, cfg.loop) for name, sc in sets.items() if sc} if sampled else {}
    nominal_plant = discretise([nominal_scenario(cfg.nominal)], cfg.loop) if sampled else None
    for name, law in laws.items():
        entry: dict[str, Any] = {"label": law.label, "K": law.K.tolist()}
        if sampled:
            entry["nominal"] = dict(
                zip(METRIC_NAMES, _loop_rows(law.K, nominal_plant, cfg)[0].tolist(), strict=True)
            )
        else:
            entry["nominal"] = simulate(law, cfg.nominal, cfg.spec).metrics().to_dict()
        check = stability_check(law.K, cfg.loop, gate_plants)
        entry["loop_check"] = check.record()
        for set_name, scen in sets.items():
            if not scen:
                continue
            if sampled:
                entry[set_name] = rows_summary(_loop_rows(law.K, plants[set_name], cfg))
            else:
                res = simulate_batch(law, as_params(scen), cfg.spec, jit=cfg.jit != "off")
                entry[set_name] = metric_summary(res)
            if not sampled:  # the design model's poles; the sampled loop's are in loop_check
                entry[set_name]["max_real_part"] = max_real_part(law.K, as_params(scen))
        table[name] = entry
        progress(
            f"  evaluated {name}: nominal settling "
            f"{_fmt(entry['nominal']['settling_time_s'])} s, "
            f"peak alpha {entry['nominal']['peak_tip_deflection_deg']:.2f} deg; "
            f"loop that runs: {'stable' if check.passed else 'UNSTABLE'} "
            f"(worst radius gauge {check.worst_radius['gauge']:.6f}, "
            f"tip {check.worst_radius['tip']:.6f})"
        )
    return table


def _loop_rows(K: np.ndarray, plants: Any, cfg: TuneConfig) -> np.ndarray:
    """Exact metrics (exact clamp) of K on sampled plants, one row per scenario."""
    rec = simulate_sampled(
        K, plants, theta_d=cfg.spec.theta_d, duration=cfg.spec.duration, v_max=cfg.spec.v_max
    )
    return rec.metrics_rows()


EXCHANGE_ROUNDS = 3
"""Most re-solves of the corner exchange in :func:`_tune_with_corner_exchange`."""
EXCHANGE_PER_ROUND = 4
"""Corners added per reading and round."""


def _tune_with_corner_exchange(
    cfg: TuneConfig,
    mode: str,
    scenarios: list[Scenario],
    corners: list[Scenario],
    corner_plants: dict[str, Any],
    warm: list,
    progress: Progress,
    reuse: TuneProblem | None = None,
) -> tuple[TuneProblem, TuneResult]:
    """Tune, then make the result stable at the box corners by scenario exchange.

    The NLP's stability constraints cover the tuning scenarios; the box's corners (2^11 of
    them: too many to constrain at every iterate) are checked after each solve, and the
    few whose sampled loop decays slower than sigma_min (either alpha reading) join the
    stability constraints (not the objective) for a warm-started re-solve, at most
    :data:`EXCHANGE_ROUNDS` times. The hold-out set never enters the tuning, so its check
    stays independent. Design model: one plain solve.
    """
    # ``reuse``: a problem over the same scenarios whose compiled objective is taken over
    problem = build_problem(cfg, scenarios, mode=mode, progress=progress, reuse=reuse)
    result = tune(cfg, scenarios, mode=mode, progress=progress, problem=problem, warm_starts=warm)
    if cfg.loop_model != "sampled" or not corner_plants:
        return problem, result
    extra: list[Scenario] = []
    limit = math.exp(-cfg.sigma_min * cfg.loop.dt)  # decays slower than sigma_min
    quiet = dataclasses.replace(cfg, multistart=0)
    for round_ in range(1, EXCHANGE_ROUNDS + 1):
        if not result.success or result.gains is None:
            break
        K = cl_law(result.gains, cfg.nominal, cfg.friction).K
        worst: list[int] = []
        for plants in corner_plants.values():
            rho = spectral_radius(K, plants)
            bad = np.flatnonzero(rho > limit)
            worst += bad[np.argsort(-rho[bad])][:EXCHANGE_PER_ROUND].tolist()
        added = [corners[i] for i in sorted(set(worst)) if corners[i] not in extra]
        if not added:
            break
        extra += added
        progress(
            f"tune [{mode}]: exchange round {round_}: {len(added)} box corners are unstable; "
            f"re-solving with them in the stability constraints ({len(extra)} in all)"
        )
        previous = problem
        problem = build_problem(
            quiet,
            scenarios,
            mode=mode,
            progress=progress,
            stability_extra=extra,
            reuse=problem,
        )
        again = tune(
            quiet,
            scenarios,
            mode=mode,
            progress=progress,
            problem=problem,
            warm_starts=[result.gains],
        )
        if not again.success:
            progress(
                f"tune [{mode}]: the re-solve found no feasible point ({again.message}); "
                "keeping the previous result (the corner check below decides)"
            )
            problem = previous
            break
        result = again
    return problem, result


def _fmt(v: float, digits: int = 3) -> str:
    return "inf" if v == math.inf else f"{v:.{digits}f}"


def _comparison_markdown(table: dict[str, dict[str, Any]], set_name: str) -> str:
    head = (
        "| controller | nominal settling [s] | worst settling [s] | settled | "
        "worst overshoot [%] | worst peak α [deg] | worst peak V_cmd [V] | "
        "worst saturated | median settling [s] |"
    )
    lines = [head, "|" + "---|" * 9]
    for name, e in table.items():
        s = e.get(set_name)
        if not s:
            continue
        lines.append(
            f"| {name}: {e['label']} | {_fmt(e['nominal']['settling_time_s'])} | "
            f"{_fmt(s['settling_time_s']['worst'])} | {100 * s['settled_fraction']:.0f}% | "
            f"{_fmt(s['overshoot_pct']['worst'], 1)} | "
            f"{_fmt(s['peak_tip_deflection_deg']['worst'], 2)} | "
            f"{_fmt(s['peak_command_V']['worst'], 1)} | "
            f"{_fmt(s['saturated_fraction']['worst'], 3)} | "
            f"{_fmt(s['settling_time_s']['median'])} |"
        )
    return "\n".join(lines)


def _existing_is_better(
    path: Path, problem: TuneProblem, new_objective: float, progress: Progress
) -> tuple[bool, str]:
    """Whether ``path`` holds valid gains at least as good as the new result on this problem."""
    if not path.exists():
        return False, ""
    try:
        old = load_gains_file(path, require_validation=False)
    except GainsFileError as exc:
        progress(f"tune: existing {path.name} is invalid and will be replaced ({exc})")
        return False, ""
    if old.friction != problem.cfg.friction:
        return False, ""  # a different law: not comparable on this problem
    violation = problem.law_violation(old.gains, old.K)
    if violation > 1e-6:
        progress(
            f"tune: existing {path.name} breaks this study's constraints "
            f"(violation {violation:.3g}) and will be replaced"
        )
        return False, ""
    J_old = problem.aggregate_value(problem.objectives_of_law(old.K, old.gains))
    if J_old <= new_objective:
        return True, (
            f"kept the existing {path.name}: its objective {J_old:.4f} on these "
            f"scenarios is not worse than the new result's {new_objective:.4f}"
        )
    return False, ""


def run_tune_job(cfg: TuneConfig, out: Path, progress: Progress = lambda _: None) -> TuneOutcome:
    """Run the whole default job into ``out`` (see the module docstring); with
    ``tune.objective = "spec"`` (the default) the spec-driven job of
    :mod:`tuner.tuning.spec_job`."""
    if cfg.objective == "spec":
        from tuner.tuning.spec_job import run_spec_job

        return run_spec_job(cfg, out, progress)
    t_start = time.perf_counter()
    sets = cfg.scenario_sets()
    scenarios, holdout, corners = sets["tuning"], sets["holdout"], sets["corners"]
    progress(
        f"tune: {len(scenarios)} scenarios (seed {cfg.seed}), hold-out "
        f"{len(holdout)} (seed {cfg.holdout_seed}), {len(corners)} box corners; "
        f"mode {cfg.mode}, {cfg.aggregate}, tuned on the "
        + (cfg.loop.label if cfg.loop_model == "sampled" else "continuous design model")
    )

    # epsilon,c0 first: its optimum is a warm start of mode all (which contains it)
    results: dict[str, TuneResult] = {}
    problems: dict[str, TuneProblem] = {}
    gate_plants = discretise_sets(cfg.loop, {"holdout": holdout, "corners": corners})
    for mode in ("epsilon,c0", "all"):
        warm = (
            [results["epsilon,c0"].gains]
            if mode == "all" and results["epsilon,c0"].gains is not None
            else []
        )
        # the epsilon,c0 optimum is a warm start (and the fallback) of mode all: the corner
        # exchange is spent only on the mode that is meant to ship
        exchange = gate_plants.get("corners", {}) if mode == cfg.mode else {}
        problems[mode], results[mode] = _tune_with_corner_exchange(
            cfg, mode, scenarios, corners, exchange, warm, progress, problems.get("epsilon,c0")
        )
    main = results[cfg.mode]
    out.mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------------ exact evaluation
    p = cfg.nominal
    laws: dict[str, LinearLaw] = {
        "paper eps=20": cl_law(cfg.start.replace(epsilon=20.0, c0=0.2), p, cfg.friction),
        "paper eps=30": cl_law(cfg.start.replace(epsilon=30.0, c0=0.2), p, cfg.friction),
    }
    for mode, key in (("epsilon,c0", "tuned eps,c0"), ("all", "tuned all")):
        if results[mode].gains is not None:
            laws[key] = cl_law(results[mode].gains, p, cfg.friction)
    laws["PFL"] = pfl_law(p, friction=cfg.friction)
    laws["LQR"] = lqr_law(p)
    progress("tune: exact metrics (exact clamp) on nominal, tuning and hold-out sets")
    table = _evaluate(laws, cfg, {"tuning": scenarios, "holdout": holdout}, gate_plants, progress)

    # ------------------------------------------------------------------ the gate
    # Only gains stable on the loop that runs (every hold-out scenario and box corner,
    # gauge and tip readings) may ship; prefer the configured mode, else the other.
    candidates = [cfg.mode] + [m for m in ("all", "epsilon,c0") if m != cfg.mode]
    keys = {"all": "tuned all", "epsilon,c0": "tuned eps,c0"}
    chosen: str | None = None
    gate_notes: list[str] = []
    for mode in candidates:
        key = keys[mode]
        if key not in table or not results[mode].success:
            continue
        check = table[key]["loop_check"]
        if check["verdict"] == "pass":
            chosen = mode
            break
        gate_notes.append(f"the {mode} result fails on the {check['model']}: {check['reason']}")
    if chosen is not None and chosen != cfg.mode:
        gate_notes.append(f"shipping the {chosen} result instead, which passes")
    for line in gate_notes:
        progress(f"tune: {line}")
    main = results[chosen] if chosen is not None else results[cfg.mode]
    ship_failed = chosen is None

    # ------------------------------------------------------------------ outputs
    tuned_key = keys[chosen] if chosen is not None else keys[cfg.mode]
    gains_path = out / "gains.json"
    gains_written = False
    note = ""
    config_prov = {"document": cfg.document, "box": cfg.box.to_spec()}
    if main.success and main.gains is not None and not ship_failed:
        better, note = _existing_is_better(gains_path, problems[chosen], main.objective, progress)
        metrics_block = {
            "nominal": table[tuned_key]["nominal"],
            "robust": {
                "tuning": table[tuned_key]["tuning"],
                **({"holdout": table[tuned_key]["holdout"]} if holdout else {}),
            },
        }
        prov = provenance(config=config_prov, seed=cfg.seed, solver_status=main.status)
        target = out / "gains.new.json" if better else gains_path
        write_gains_file(
            target,
            main.gains,
            p,
            friction=cfg.friction,
            voltage_limit_V=cfg.spec.v_max,
            metrics=metrics_block,
            prov=prov,
            validation=table[tuned_key]["loop_check"],
        )
        gains_written = not better
        if better:
            progress(f"tune: {note}; the new gains are in {target.name}")
    elif ship_failed and any(r.success for r in results.values()):
        progress(
            "tune: FAILED: no tuned gains are stable on the loop that runs for every "
            "hold-out scenario and corner; no gains file written"
        )
    else:
        progress(f"tune: FAILED: {main.message}; no gains file written")

    per_scenario = []
    if tuned_key in laws:
        tuned_law = laws[tuned_key]
        for i, r in enumerate(_records(tuned_law, scenarios, cfg)):
            per_scenario.append(
                {
                    "index": i,
                    "parameters": scenarios[i].params.to_dict(),
                    "modal_damping": scenarios[i].modal_damping,
                    "gauge_gain": scenarios[i].gauge_gain,
                    **r.metrics().to_dict(),
                }
            )
        nominal_result = _records(tuned_law, [nominal_scenario(p)], cfg)[0]
        fine = (
            {}
            if cfg.loop_model == "sampled"  # exact discretisation: no step to halve
            else simulate(
                tuned_law,
                p,
                SimulationSpec(
                    theta_d=cfg.spec.theta_d,
                    duration=cfg.spec.duration,
                    dt=cfg.spec.dt / 4,
                    v_max=cfg.spec.v_max,
                ),
            )
            .metrics()
            .to_dict()
        )
        save_figure(
            plot_response(
                nominal_result,
                f"{tuned_key} ({cfg.aggregate}), nominal plant, {_model_name(cfg)}:\n"
                f"{tuned_law.label}",
            ),
            out / "response_nominal.png",
        )
        save_figure(
            plot_envelope(
                {
                    "paper ε=30, c0=0.2": _records(laws["paper eps=30"], scenarios, cfg),
                    f"tuned ({tuned_key.removeprefix('tuned ')})": _records(
                        tuned_law, scenarios, cfg
                    ),
                },
                title=f"Envelope over {len(scenarios)} tuning scenarios ({_model_name(cfg)})",
            ),
            out / "envelope.png",
        )
    else:
        fine = {}

    solver = {mode: _result_dict(r) for mode, r in results.items()}
    metrics_doc = {
        "model": _model_name(cfg),
        "shipped_mode": chosen,
        "gate": gate_notes,
        "mode": cfg.mode,
        "aggregate": cfg.aggregate,
        "solver": solver,
        "comparison": table,
        "tuned_per_scenario": per_scenario,
        "integration_check": {"dt_s": cfg.spec.dt / 4, "nominal": fine},
        "reference_terms": problems[cfg.mode].reference_terms,
    }
    atomic_write_json(out / "metrics.json", metrics_doc)
    elapsed = time.perf_counter() - t_start
    report = _report(
        cfg, results, table, holdout, elapsed, gains_written, note, fine, tuned_key, gate_notes
    )
    atomic_write_text(out / "report.md", report)
    if ship_failed:
        return TuneOutcome(
            out=out,
            exit_code=EXIT_NOT_CONVERGED,
            result=main,
            gains_written=False,
            summary=(
                "no tuned gains are stable on the loop that runs: " + "; ".join(gate_notes)
                if gate_notes
                else main.message
            ),
        )
    if not main.success:
        return TuneOutcome(
            out=out,
            exit_code=EXIT_NOT_CONVERGED,
            result=main,
            gains_written=False,
            summary=main.message,
        )
    return TuneOutcome(
        out=out,
        exit_code=0,
        result=main,
        gains_written=gains_written,
        summary=_comparison_markdown(table, "holdout" if holdout else "tuning"),
    )


def _model_name(cfg: TuneConfig) -> str:
    return cfg.loop.label if cfg.loop_model == "sampled" else "continuous design model"


def _records(law: LinearLaw, scenarios: list[Scenario], cfg: TuneConfig) -> list[SimulationResult]:
    """Step responses of ``law`` on the tuning model (sampled loop or design model)."""
    if cfg.loop_model == "design":
        return simulate_batch(law, as_params(scenarios), cfg.spec, jit=cfg.jit != "off")
    rec = simulate_sampled(
        law.K,
        discretise(scenarios, cfg.loop),
        theta_d=cfg.spec.theta_d,
        duration=cfg.spec.duration,
        v_max=cfg.spec.v_max,
    )
    return rec.results(cfg.spec, law.label, cfg.loop.delay_samples)


def _result_dict(r: TuneResult) -> dict[str, Any]:
    return {
        "success": r.success,
        "status": r.status,
        "message": r.message,
        "gains": r.gains.to_dict() if r.gains else None,
        "objective": r.objective,
        "start_objective": r.start_objective,
        "iterations": r.iterations,
        "time_s": r.time_s,
        "jit": r.jit,
        "starts": [
            {
                "index": s.index,
                "start_gains": s.start_gains,
                "gains": s.gains.to_dict() if s.gains else None,
                "objective": s.objective,
                "status": s.status,
                "feasible": s.feasible,
                "iterations": s.iterations,
                "time_s": s.time_s,
                "max_violation": s.max_violation,
                "max_real_part": s.max_real_part,
            }
            for s in r.starts
        ],
    }


def _report(
    cfg: TuneConfig,
    results: dict[str, TuneResult],
    table: dict[str, Any],
    holdout: list,
    elapsed: float,
    gains_written: bool,
    note: str,
    fine: dict[str, float],
    tuned_key: str,
    gate_notes: list[str],
) -> str:
    main = results[cfg.mode]
    model = _model_name(cfg)
    lines = [f"# cltune tune report ({cfg.mode}, {cfg.aggregate})", ""]
    lines.append(
        f"Tuned and evaluated on the **{model}**. Step "
        f"{math.degrees(cfg.spec.theta_d):g} deg, {cfg.spec.duration:g} s, clamp "
        f"±{cfg.spec.v_max:g} V, friction `{cfg.friction}`; {cfg.scenarios} scenarios "
        f"({cfg.sampler}, seed {cfg.seed}{', + corners' if cfg.corners else ''}); hold-out "
        f"{len(holdout)} (seed {cfg.holdout_seed}). Total time {elapsed:.1f} s."
    )
    lines += ["", "## Solver", ""]
    for mode, r in results.items():
        g = r.gains
        gtxt = ", ".join(f"{k}={v:.6g}" for k, v in g.to_dict().items()) if g else "none"
        lines.append(
            f"- **{mode}**: {'success' if r.success else 'FAILED'} ({r.status}); "
            f"{r.message}; {r.iterations} iterations, {r.time_s:.1f} s, "
            f"{'JIT' if r.jit else 'VM'}; gains: {gtxt}"
        )
    lines += ["", "## Which gains ship", ""]
    lines.append(
        "Gains ship only if the loop that runs — the "
        f"{cfg.loop.label.replace('alpha from the strain gauge', 'alpha from the gauge')} — "
        "is stable (spectral radius < 1) for every hold-out scenario and every box corner, "
        "with alpha read by the strain gauge and by the true tip angle."
    )
    lines.append("")
    for line in gate_notes:
        lines.append(f"- {line}")
    shipped = tuned_key in table and table[tuned_key]["loop_check"]["verdict"] == "pass"
    if shipped and gains_written:
        lines.append(f"\n**use these gains: gains.json** ({tuned_key}).")
    elif shipped:
        lines.append(f"\ngains.json NOT replaced: {note}.")
    elif not main.success:
        lines.append(f"\n**No feasible gains: {main.message}. No gains file was written.**")
    else:
        lines.append(
            "\n**No tuned gains pass the check on the loop that runs. No gains file was written.**"
        )
    lines += ["", _loop_check_markdown(table)]
    lines.append("")
    lines.append(
        "The optimiser minimises smooth surrogates (ITAE for settling, the L^"
        f"{cfg.weights.peak_p} norm of alpha for its peak, ISE of alpha) with the smooth "
        f"clamp; every number below is the exact metric with the exact clamp on the {model} "
        "(settled: inside the 2 % band for the hold time before the record ends)."
    )
    for set_name, title in (("tuning", "Tuning scenarios"), ("holdout", "Hold-out scenarios")):
        if set_name == "holdout" and not holdout:
            continue
        lines += ["", f"## {title} ({model})", "", _comparison_markdown(table, set_name)]
    if fine and tuned_key in table:
        coarse = table[tuned_key]["nominal"]
        lines += [
            "",
            "## Integration check (design model)",
            "",
            f"Nominal metrics of the tuned gains at dt/4 = {cfg.spec.dt / 4 * 1e3:g} ms: "
            f"settling {_fmt(fine['settling_time_s'])} s "
            f"(vs {_fmt(coarse['settling_time_s'])}), "
            f"peak α {fine['peak_tip_deflection_deg']:.4f} deg "
            f"(vs {coarse['peak_tip_deflection_deg']:.4f}).",
        ]
    lines += ["", "Figures: `response_nominal.png`, `envelope.png`.", ""]
    return "\n".join(lines)


def _loop_check_markdown(table: dict[str, Any]) -> str:
    """Worst spectral radius and decay rate of every law on the loop that runs."""
    lines = [
        "| controller | verdict | worst ρ (gauge) | decay [1/s] | worst ρ (tip) | decay [1/s] |",
        "|---|---|---|---|---|---|",
    ]
    for name, e in table.items():
        c = e["loop_check"]
        r, d = c["worst_spectral_radius"], c["worst_decay_rate_per_s"]
        lines.append(
            f"| {name} | {'stable' if c['verdict'] == 'pass' else '**UNSTABLE**'} | "
            f"{r['gauge']:.6f} | {d['gauge']:+.3f} | {r['tip']:.6f} | {d['tip']:+.3f} |"
        )
    counts = next(iter(table.values()))["loop_check"]["scenarios"] if table else {}
    where = ", ".join(f"{v} {k}" for k, v in counts.items())
    return "\n".join(lines) + f"\n\nChecked on {where} (exact eigenvalues)."
