"""The ``cltune tune`` job: tune, validate on exact metrics, compare, write files and figures.

Data flow: config -> scenarios (and a fresh hold-out set) -> robust NLP (both modes, or
those asked for) ->
exact metrics (exact clamp, the record's grid) of the tuned gains, the paper's gains and the
PFL / LQR baselines on the same scenarios -> the stability gate on the loop that runs
(:func:`tuner.tuning.shipping.stability_gate`) -> gains.json
(:func:`tuner.tuning.shipping.ship_gains`), metrics.json, report.md
(:func:`tuner.tuning.report.tune_report`), figures; with ``failed-`` in front of those four
names when no gains ship (exit 4, :func:`tuner.tuning.shipping.run_file`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import atomic_write_json, atomic_write_text
from plant.errors import ConfigError
from plant.uncertainty import Scenario
from tuner.control.baselines import lqr_law, pfl_law
from tuner.control.cl_law import cl_law
from tuner.control.linear_law import LinearLaw
from tuner.plots.common import plot_envelope, save_figure
from tuner.progress import counting
from tuner.sim.closed_loop import (
    SimulationResult,
    SimulationSpec,
    max_real_part,
    simulate,
    simulate_batch,
)
from tuner.sim.metrics import METRIC_NAMES, metric_summary
from tuner.sim.sampled_loop import (
    discretise,
    discretise_sets,
    nominal_scenario,
    simulate_sampled,
    stability_check,
)
from tuner.tuning import shipping
from tuner.tuning.config import TuneConfig
from tuner.tuning.optimiser import TuneProblem, TuneResult, as_params, build_problem, tune
from tuner.tuning.report import comparison_markdown, fmt, model_name, tune_report
from tuner.tuning.shipping import PAPER_LABEL, TuneOutcome

__all__ = ["TuneOutcome", "run_tune_job"]

Progress = Callable[[str], None]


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
                entry[set_name] = metric_summary(_loop_rows(law.K, plants[set_name], cfg))
            else:
                res = simulate_batch(law, as_params(scen), cfg.spec, jit=cfg.jit != "off")
                entry[set_name] = metric_summary(
                    [[r.metrics().to_dict()[k] for k in METRIC_NAMES] for r in res]
                )
            if not sampled:  # the design model's poles; the sampled loop's are in loop_check
                entry[set_name]["max_real_part"] = max_real_part(law.K, as_params(scen))
        table[name] = entry
        progress(
            f"  evaluated {name}: nominal settling "
            f"{fmt(entry['nominal']['settling_time_s'])} s, "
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
    quiet = dataclasses.replace(cfg, multistart=0)
    for round_ in range(1, EXCHANGE_ROUNDS + 1):
        if not result.success or result.gains is None:
            break
        K = cl_law(result.gains, cfg.nominal, cfg.friction).K
        added = shipping.slow_corners(K, corners, corner_plants, cfg, extra)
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


def _existing_is_better(
    path: Path, problem: TuneProblem, new_objective: float, progress: Progress
) -> tuple[bool, str]:
    """Whether ``path`` holds valid, validated gains at least as good as the new result on
    this problem."""
    old = shipping.existing_gains(path, progress)
    if old is None:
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


MODE_KEYS = {"all": "tuned all", "epsilon,c0": "tuned eps,c0"}
"""The table entry of each mode's tuned law."""


TUNE_ORDER: tuple[str, ...] = ("epsilon,c0", "all")
"""The modes the weighted job tunes, in this order (the epsilon,c0 optimum warm-starts mode
all, which contains it)."""


def run_tune_job(
    cfg: TuneConfig,
    out: Path,
    progress: Progress = lambda _: None,
    *,
    modes: Sequence[str] | None = None,
) -> TuneOutcome:
    """Run the whole default job into ``out`` (see the module docstring); with
    ``tune.objective = "spec"`` (the default) the spec-driven job of
    :mod:`tuner.tuning.spec_job`.

    Parameters
    ----------
    modes : sequence of str, optional
        The modes to tune (default: both, :data:`TUNE_ORDER`); they must include
        ``cfg.mode``, the mode preferred at the gate. The spec job tunes ``cfg.mode`` only,
        so it takes no other mode.

    Raises
    ------
    ConfigError
        ``modes`` has a name not in :data:`TUNE_ORDER`, leaves out ``cfg.mode``, or holds
        another mode with ``tune.objective = "spec"``.
    """
    modes = _modes(cfg, modes)
    out = Path(out)
    shipping.check_tune_folder(out)
    if cfg.objective == "spec":
        from tuner.tuning.spec_job import run_spec_job

        return shipping.write_set(out, lambda stage: run_spec_job(cfg, stage, progress), progress)
    return shipping.write_set(
        out, lambda stage: _run_weighted(cfg, stage, progress, modes), progress
    )


def _run_weighted(
    cfg: TuneConfig, out: Path, progress: Progress, modes: tuple[str, ...]
) -> TuneOutcome:
    """The weighted job of :func:`run_tune_job`, into the (temporary) folder ``out``."""
    t_start = time.perf_counter()
    sets = cfg.scenario_sets()
    scenarios, holdout, corners = sets["tuning"], sets["holdout"], sets["corners"]
    progress(
        f"tune: {len(scenarios)} scenarios (seed {cfg.seed}), hold-out "
        f"{len(holdout)} (seed {cfg.holdout_seed}), {len(corners)} box corners; "
        f"mode {cfg.mode}, {cfg.aggregate}, tuned on the "
        + (cfg.loop.label if cfg.loop_model == "sampled" else "continuous design model")
    )
    gate_plants = discretise_sets(cfg.loop, {"holdout": holdout, "corners": corners})
    problems, results = _tune_modes(cfg, modes, scenarios, corners, gate_plants, progress)

    laws = _laws(cfg, results)
    progress("tune: exact metrics (exact clamp) on nominal, tuning and hold-out sets")
    table = _evaluate(laws, cfg, {"tuning": scenarios, "holdout": holdout}, gate_plants, progress)
    # Only gains stable on the loop that runs (every hold-out scenario and box corner,
    # gauge and tip readings) may ship; prefer the configured mode, else the other.
    candidates = [cfg.mode] + [m for m in ("all", "epsilon,c0") if m != cfg.mode]
    candidates = [
        m for m in candidates if m in results and MODE_KEYS[m] in table and results[m].success
    ]
    chosen, gate_notes = shipping.stability_gate(
        [(m, MODE_KEYS[m]) for m in candidates], table, cfg.mode, progress
    )
    main = results[chosen or cfg.mode]
    tuned_key = MODE_KEYS[chosen or cfg.mode]

    written, kept = _ship(out, cfg, results, problems, table, chosen, bool(holdout), progress)
    shipment = shipping.Shipment(chosen, gate_notes, written, kept)
    failed = chosen is None
    per_scenario, fine = _tuned_outputs(out, cfg, laws, tuned_key, scenarios, shipment)
    metrics_doc = {
        "model": model_name(cfg),
        "shipped_mode": chosen,
        "gate": gate_notes,
        "mode": cfg.mode,
        "aggregate": cfg.aggregate,
        "solver": {mode: _result_dict(r) for mode, r in results.items()},
        "comparison": table,
        "tuned_per_scenario": per_scenario,
        "integration_check": {"dt_s": cfg.spec.dt / 4, "nominal": fine},
        "reference_terms": problems[cfg.mode].reference_terms,
    }
    atomic_write_json(shipping.run_file(out, "metrics.json", failed=failed), metrics_doc)
    report = tune_report(
        cfg,
        results,
        table,
        shipment,
        tuned_key=tuned_key,
        fine=fine,
        n_holdout=len(holdout),
        elapsed=time.perf_counter() - t_start,
    )
    atomic_write_text(shipping.run_file(out, "report.md", failed=failed), report)
    return _outcome(out, main, shipment, table, bool(holdout))


def _modes(cfg: TuneConfig, modes: Sequence[str] | None) -> tuple[str, ...]:
    """The modes to tune, in :data:`TUNE_ORDER` (see :func:`run_tune_job`)."""
    if modes is None:
        return (cfg.mode,) if cfg.objective == "spec" else TUNE_ORDER
    unknown = [m for m in modes if m not in TUNE_ORDER]
    if unknown:
        raise ConfigError(
            f"mode: unknown mode {unknown[0]!r}; expected {' or '.join(TUNE_ORDER)} "
            "(or both, separated by a comma)"
        )
    if cfg.mode not in modes:
        raise ConfigError(f"mode: the modes tuned ({' and '.join(modes)}) leave out {cfg.mode!r}")
    if cfg.objective == "spec" and set(modes) != {cfg.mode}:
        raise ConfigError(
            f"mode: the spec objective tunes one mode, got {' and '.join(modes)} (more than one "
            "needs tune.objective = 'weighted')"
        )
    return tuple(m for m in TUNE_ORDER if m in modes)


def _tune_modes(
    cfg: TuneConfig,
    modes: tuple[str, ...],
    scenarios: list[Scenario],
    corners: list[Scenario],
    gate_plants: dict[str, Any],
    progress: Progress,
) -> tuple[dict[str, TuneProblem], dict[str, TuneResult]]:
    """The ``modes``, epsilon,c0 first: its optimum is a warm start (and the fallback) of
    mode all, which contains it; the corner exchange is spent only on the mode meant to
    ship. A bar on ``progress`` counts the modes (each mode's starts: a bar inside it)."""
    results: dict[str, TuneResult] = {}
    problems: dict[str, TuneProblem] = {}
    with counting(progress, len(modes), "tune: modes") as advance:
        for mode in modes:
            first = results.get("epsilon,c0")
            warm = [first.gains] if mode == "all" and first and first.gains is not None else []
            exchange = gate_plants.get("corners", {}) if mode == cfg.mode else {}
            problems[mode], results[mode] = _tune_with_corner_exchange(
                cfg, mode, scenarios, corners, exchange, warm, progress, problems.get("epsilon,c0")
            )
            advance()
    return problems, results


def _laws(cfg: TuneConfig, results: dict[str, TuneResult]) -> dict[str, LinearLaw]:
    """The paper's gains (eps = 20 and 30), each mode's tuned gains, PFL and LQR."""
    p = cfg.nominal
    laws: dict[str, LinearLaw] = {
        "paper eps=20": cl_law(cfg.start.replace(epsilon=20.0, c0=0.2), p, cfg.friction),
        "paper eps=30": cl_law(cfg.start.replace(epsilon=30.0, c0=0.2), p, cfg.friction),
    }
    for mode, key in (("epsilon,c0", "tuned eps,c0"), ("all", "tuned all")):
        if mode in results and results[mode].gains is not None:
            laws[key] = cl_law(results[mode].gains, p, cfg.friction)
    laws["PFL"] = pfl_law(p, friction=cfg.friction)
    laws["LQR"] = lqr_law(p)
    return laws


def _ship(
    out: Path,
    cfg: TuneConfig,
    results: dict[str, TuneResult],
    problems: dict[str, TuneProblem],
    table: dict[str, dict[str, Any]],
    chosen: str | None,
    has_holdout: bool,
    progress: Progress,
) -> tuple[bool, str]:
    """Write the chosen mode's gains file (or gains.new.json when the existing gains.json
    scores at least as well), or say why none is written; returns (gains.json written,
    why the existing file was kept)."""
    main = results[chosen or cfg.mode]
    if main.success and main.gains is not None and chosen is not None:
        key = MODE_KEYS[chosen]
        keep = _existing_is_better(
            out / shipping.GAINS_FILE, problems[chosen], main.objective, progress
        )
        metrics_block = {
            "nominal": table[key]["nominal"],
            "robust": {
                "tuning": table[key]["tuning"],
                **({"holdout": table[key]["holdout"]} if has_holdout else {}),
            },
        }
        written = shipping.ship_gains(
            out,
            cfg,
            main.gains,
            friction=cfg.friction,
            metrics=metrics_block,
            solver_status=main.status,
            validation=table[key]["loop_check"],
            keep_existing=keep,
            progress=progress,
        )
        return written, keep[1]
    if chosen is None and any(r.success for r in results.values()):
        progress(
            "tune: FAILED: no tuned gains are stable on the loop that runs for every "
            "hold-out scenario and corner; no gains file written"
        )
    else:
        progress(f"tune: FAILED: {main.message}; no gains file written")
    return False, ""


def _tuned_outputs(
    out: Path,
    cfg: TuneConfig,
    laws: dict[str, LinearLaw],
    tuned_key: str,
    scenarios: list[Scenario],
    shipment: shipping.Shipment,
) -> tuple[list[dict[str, Any]], dict[str, float]]:
    """The tuned law's metrics on every tuning scenario, the design model's integration
    check (nominal plant at dt/4; none on the sampled loop, an exact discretisation) and the
    figures (``shipment``: what shipped; none: a run that ships nothing,
    :func:`tuner.tuning.shipping.run_file`); nothing without a tuned law."""
    if tuned_key not in laws:
        return [], {}
    tuned_law = laws[tuned_key]
    per_scenario = [
        {
            "index": i,
            "parameters": scenarios[i].params.to_dict(),
            "modal_damping": scenarios[i].modal_damping,
            "gauge_gain": scenarios[i].gauge_gain,
            **r.metrics().to_dict(),
        }
        for i, r in enumerate(_records(tuned_law, scenarios, cfg))
    ]
    fine: dict[str, float] = {}
    if cfg.loop_model != "sampled":
        quarter = SimulationSpec(
            theta_d=cfg.spec.theta_d,
            duration=cfg.spec.duration,
            dt=cfg.spec.dt / 4,
            v_max=cfg.spec.v_max,
        )
        fine = simulate(tuned_law, cfg.nominal, quarter).metrics().to_dict()
    _figures(out, cfg, _figure_laws(out, cfg, laws, tuned_key, shipment), scenarios)
    return per_scenario, fine


def _figure_laws(
    out: Path,
    cfg: TuneConfig,
    laws: dict[str, LinearLaw],
    tuned_key: str,
    shipment: shipping.Shipment,
) -> tuple[dict[str, LinearLaw], str, bool]:
    """The laws of the figures by legend label, named by the file that holds them:
    gains.json (shipped); when the folder's existing gains.json was kept, it and this run's
    gains.new.json; for a failed run the tuned law, not shipped; and always the paper's
    gains. Also the title's note (another mode ships than the configured one; a failed run)
    and whether the run failed."""
    shown: dict[str, LinearLaw] = {}
    label, kept = shipping.figure_labels(
        out, tuned_key, shipped=shipment.name is not None, written=shipment.written
    )
    if kept is not None:
        shown[kept[0]] = LinearLaw(name="cl", K=kept[1], label=kept[0])
    shown[label] = laws[tuned_key]
    note = "FAILED run: no gains file written" if shipment.name is None else ""
    if shipment.name is not None and shipment.name != cfg.mode:
        note = f"mode {cfg.mode} failed the stability gate; mode {shipment.name} ships"
    shown[PAPER_LABEL] = laws["paper eps=30"]
    return shown, note, shipment.name is None


def _figures(
    out: Path,
    cfg: TuneConfig,
    shown: tuple[dict[str, LinearLaw], str, bool],
    scenarios: list[Scenario],
) -> None:
    """response_nominal.png (the nominal plant) and envelope.png (over the tuning
    scenarios) of the ``shown`` laws (:func:`_figure_laws`: label -> law, the title's note,
    failed); ``failed-`` in front for a run that ships nothing."""
    laws, note, failed = shown
    extra = f"\n{note}" if note else ""
    nominal = [nominal_scenario(cfg.nominal)]
    save_figure(
        plot_envelope(
            {label: _records(law, nominal, cfg) for label, law in laws.items()},
            title=f"Nominal plant, {model_name(cfg)}, {cfg.aggregate} aggregate{extra}",
        ),
        shipping.run_file(out, "response_nominal.png", failed=failed),
    )
    save_figure(
        plot_envelope(
            {label: _records(law, scenarios, cfg) for label, law in laws.items()},
            title=f"Envelope over {len(scenarios)} tuning scenarios ({model_name(cfg)}){extra}",
        ),
        shipping.run_file(out, "envelope.png", failed=failed),
    )


def _outcome(
    out: Path, main: TuneResult, shipment: shipping.Shipment, table: dict, has_holdout: bool
) -> TuneOutcome:
    """Exit 0 with the comparison table when gains ship; else exit 4 with the reason."""
    if shipment.name is None:
        summary = (
            "no tuned gains are stable on the loop that runs: " + "; ".join(shipment.notes)
            if shipment.notes
            else main.message
        )
    elif not main.success:
        summary = main.message
    else:
        return TuneOutcome(
            out=out,
            shipped=True,
            result=main,
            gains_written=shipment.written,
            summary=comparison_markdown(table, "holdout" if has_holdout else "tuning"),
        )
    return TuneOutcome(
        out=out,
        shipped=False,
        result=main,
        gains_written=False,
        summary=summary,
    )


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
    """One mode's TuneResult for metrics.json, every start included."""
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
