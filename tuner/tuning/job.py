"""The ``cltune tune`` job: the spec job (:mod:`tuner.tuning.spec_job`, the default) or the
weighted objective on the design model (the paper's reproduction), written as a set.

Data flow of the weighted job: config -> design-model scenarios (and a fresh hold-out set) ->
robust NLP (both modes, or those asked for, :mod:`tuner.tuning.optimiser`) -> exact metrics
(exact clamp, the record's grid) of the tuned gains, the paper's gains and the PFL / LQR
baselines on the same scenarios -> the stability gate on the loop that runs
(:func:`tuner.tuning.shipping.stability_gate`) -> gains.json (:func:`tuner.tuning.shipping.ship`),
metrics.json, report.md (:func:`tuner.tuning.report.tune_report`), figures; with ``failed-``
in front of those four names when no gains ship (exit 4,
:func:`tuner.tuning.shipping.run_file`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from plant.errors import ConfigError
from plant.uncertainty import Scenario
from tuner.control.gains_file import LoadedGains
from tuner.control.linear_law import LinearLaw
from tuner.plots.common import plot_envelope
from tuner.progress import counting
from tuner.sim.closed_loop import (
    SimulationResult,
    SimulationSpec,
    max_real_part,
    simulate,
    simulate_batch,
)
from tuner.sim.metrics import METRIC_NAMES, metric_summary
from tuner.sim.sampled_loop import discretise_sets, stability_check
from tuner.tuning import shipping
from tuner.tuning.config import TuneConfig, load_tune_config
from tuner.tuning.optimiser import TuneProblem, TuneResult, as_params, build_problem, tune
from tuner.tuning.report import comparison_markdown, fmt, model_name, tune_report
from tuner.tuning.shipping import TuneOutcome

__all__ = ["TuneOutcome", "run_tune_job", "tune_study"]

Progress = Callable[[str], None]


def _evaluate(
    laws: dict[str, LinearLaw],
    cfg: TuneConfig,
    sets: dict[str, list[Scenario]],
    gate_plants: dict[str, Any],
    progress: Progress,
) -> dict[str, dict[str, Any]]:
    """Exact metrics of every law on the nominal plant and every scenario set, on the
    design model, and every law's stability on the loop that runs."""
    table: dict[str, dict[str, Any]] = {}
    for name, law in laws.items():
        entry: dict[str, Any] = {"label": law.label, "K": law.K.tolist()}
        entry["nominal"] = simulate(law, cfg.nominal, cfg.spec).metrics().to_dict()
        check = stability_check(law.K, cfg.loop, gate_plants)
        entry["loop_check"] = check.record()
        for set_name, scen in sets.items():
            if not scen:
                continue
            res = simulate_batch(law, as_params(scen), cfg.spec, jit=cfg.jit != "off")
            entry[set_name] = metric_summary(
                [[r.metrics().to_dict()[k] for k in METRIC_NAMES] for r in res]
            )
            # the design model's poles; the sampled loop's are in loop_check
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


def _judge(problem: TuneProblem, new_objective: float, progress: Progress) -> shipping.Judge:
    """The folder's gains are at least as good when they are the same law (friction mode),
    meet this problem's constraints and score no worse on its objective."""

    def judge(old: LoadedGains) -> tuple[bool, str]:
        if old.friction != problem.cfg.friction:
            return False, ""  # a different law: not comparable on this problem
        name = shipping.GAINS_FILE
        violation = problem.law_violation(old.gains, old.K)
        if violation > 1e-6:
            progress(
                f"tune: existing {name} breaks this study's constraints "
                f"(violation {violation:.3g}) and will be replaced"
            )
            return False, ""
        J_old = problem.aggregate_value(problem.objectives_of_law(old.K, old.gains))
        if J_old <= new_objective:
            return True, (
                f"kept the existing {name}: its objective {J_old:.4f} on these "
                f"scenarios is not worse than the new result's {new_objective:.4f}"
            )
        return False, ""

    return judge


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


def tune_study(
    out: str | Path,
    config: str | Path | None = None,
    *,
    overrides: dict[str, dict[str, Any]] | None = None,
    params_file: str | Path | None = None,
    progress: Progress = lambda _: None,
) -> TuneOutcome:
    """``cltune tune`` as a function (``tuner.tune``): the study ``config`` over the embedded
    default (the spec objective on the sampled loop; ``overrides``: tables as the flags set
    them), run into ``out`` (:func:`run_tune_job`)."""
    cfg = load_tune_config(config, overrides=overrides, params_file=params_file)
    return run_tune_job(cfg, Path(out), progress)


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
        f"mode {cfg.mode}, {cfg.aggregate}, tuned on the continuous design model"
    )
    gate_plants = discretise_sets(cfg.loop, {"holdout": holdout, "corners": corners})
    problems, results = _tune_modes(cfg, modes, scenarios, progress)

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

    written, kept = shipping.ship(
        out,
        cfg,
        _candidate(cfg, main, table[tuned_key], bool(holdout)) if chosen else None,
        judge=_judge(problems[chosen or cfg.mode], main.objective, progress),
        refusal="no tuned gains are stable on the loop that runs for every hold-out scenario "
        "and corner"
        if any(r.success for r in results.values())
        else main.message,
        progress=progress,
    )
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
    shipping.write_run(out, failed=failed, metrics=metrics_doc, report=report)
    if chosen is not None:
        summary = comparison_markdown(table, "holdout" if holdout else "tuning")
    elif gate_notes:
        summary = "no tuned gains are stable on the loop that runs: " + "; ".join(gate_notes)
    else:
        summary = main.message
    return shipping.outcome(out, shipment, summary, main)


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
    cfg: TuneConfig, modes: tuple[str, ...], scenarios: list[Scenario], progress: Progress
) -> tuple[dict[str, TuneProblem], dict[str, TuneResult]]:
    """The ``modes``, epsilon,c0 first: its optimum is a warm start (and the fallback) of
    mode all, which contains it. A bar on ``progress`` counts the modes (each mode's starts:
    a bar inside it)."""
    results: dict[str, TuneResult] = {}
    problems: dict[str, TuneProblem] = {}
    with counting(progress, len(modes), "tune: modes") as advance:
        for mode in modes:
            first = results.get("epsilon,c0")
            warm = [first.gains] if mode == "all" and first and first.gains is not None else []
            problems[mode] = build_problem(cfg, scenarios, mode=mode, progress=progress)
            results[mode] = tune(
                cfg,
                scenarios,
                mode=mode,
                progress=progress,
                problem=problems[mode],
                warm_starts=warm,
            )
            advance()
    return problems, results


def _laws(cfg: TuneConfig, results: dict[str, TuneResult]) -> dict[str, LinearLaw]:
    """The paper's gains (eps = 20 and 30), each mode's tuned gains, PFL and LQR."""
    tuned = {
        MODE_KEYS[mode]: (results[mode].gains, cfg.friction)
        for mode in TUNE_ORDER
        if mode in results and results[mode].gains is not None
    }
    return shipping.laws(cfg, tuned, first=("paper eps=20", "paper eps=30"), last=("PFL", "LQR"))


def _candidate(
    cfg: TuneConfig, main: TuneResult, entry: dict[str, Any], has_holdout: bool
) -> shipping.Candidate:
    """The gains file's content for ``main``, the mode that ships (``entry``: its table
    entry)."""
    metrics_block = {
        "nominal": entry["nominal"],
        "robust": {
            "tuning": entry["tuning"],
            **({"holdout": entry["holdout"]} if has_holdout else {}),
        },
    }
    return shipping.Candidate(
        gains=main.gains,
        friction=cfg.friction,
        metrics=metrics_block,
        solver_status=main.status,
        validation=entry["loop_check"],
    )


def _tuned_outputs(
    out: Path,
    cfg: TuneConfig,
    laws: dict[str, LinearLaw],
    tuned_key: str,
    scenarios: list[Scenario],
    shipment: shipping.Shipment,
) -> tuple[list[dict[str, Any]], dict[str, float]]:
    """The tuned law's metrics on every tuning scenario, the design model's integration
    check (nominal plant at dt/4) and the figures (``shipment``: what shipped; none: a run
    that ships nothing, :func:`tuner.tuning.shipping.run_file`); nothing without a tuned
    law."""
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
) -> shipping.FigureLaws:
    """:func:`tuner.tuning.shipping.figure_laws` of the tuned law ``tuned_key``; the note
    says when another mode ships than the configured one."""
    note = ""
    if shipment.name is not None and shipment.name != cfg.mode:
        note = f"mode {cfg.mode} failed the stability gate; mode {shipment.name} ships"
    return shipping.figure_laws(out, tuned_key, laws, shipment, note)


def _figures(
    out: Path, cfg: TuneConfig, shown: shipping.FigureLaws, scenarios: list[Scenario]
) -> None:
    """envelope.png (over the tuning scenarios) and response_nominal.png (the nominal plant)
    of the ``shown`` laws (:func:`_figure_laws`), on the design model."""

    def records(_: str | None, K: np.ndarray) -> list[SimulationResult]:
        return _records(LinearLaw(name="cl", K=K), scenarios, cfg)

    shipping.write_figures(
        out,
        shown,
        plot_envelope,
        records=records,
        nominal=lambda K: _records(LinearLaw(name="cl", K=K), [cfg.nominal], cfg),
        titles=(
            f"Envelope over {len(scenarios)} tuning scenarios ({model_name(cfg)})",
            f"Nominal plant, {model_name(cfg)}, {cfg.aggregate} aggregate",
        ),
    )


def _records(law: LinearLaw, scenarios: list, cfg: TuneConfig) -> list[SimulationResult]:
    """Step responses of ``law`` on the design model."""
    return simulate_batch(law, as_params(scenarios), cfg.spec, jit=cfg.jit != "off")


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
