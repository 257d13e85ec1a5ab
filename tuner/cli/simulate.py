"""``cltune simulate``: a step response of the design model under the CL law, PFL or LQR.

Writes metrics.json, gains.json (CL only, with the check of the loop that runs) and
response.png; prints the metrics table, K and the closed-loop poles. The gains file is
validated as a controller loads it before it is written (refused: no gains file, exit 11), and
an existing gains.json is never replaced, nor the files beside it (this run's are then
gains.new.json, metrics.new.json and response.new.png). The gains file is the positional
argument (``--gains FILE`` still works, deprecated). The simulation, the gains file and the
plots are imported by the handler, so that ``--help`` loads neither CasADi nor cvxpy.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from plant.errors import ConfigError
from plant.parameters import ACTUATOR_LIMIT_V, VOLTAGE_LIMIT_MAX_V, FlexibleLinkParams
from tuner.cli._common import (
    ExitCode,
    add_choice,
    add_command,
    add_gains,
    add_out,
    bounded_float,
    finite_float,
    format_metrics,
    gains_path,
    make_out_dir,
    out_folder,
    positive_float,
    print_progress,
    print_wrote,
    quiet_print,
    voltage_limit,
)
from tuner.control.baselines import DEFAULT_LQR_Q, DEFAULT_LQR_R
from tuner.control.cl_gains import GAIN_MAX, GAIN_NAMES, CLGains
from tuner.control.linear_law import FRICTION_MODES

if TYPE_CHECKING:
    from tuner.control.linear_law import LinearLaw
    from tuner.sim.closed_loop import Poles, SimulationResult, SimulationSpec
    from tuner.sim.metrics import StepMetrics

__all__ = ["add_commands", "default_loop_check"]

RENAMED = {
    "theta_d": "--step-deg",
    "v_max": "--voltage-limit",
    "zeta": "--pfl-zeta",
    "omega_n": "--pfl-omega",
    "Q": "--lqr-q",
    "R": "--lqr-r",
}
"""Library field -> flag of ``simulate`` where the names differ."""


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``simulate`` to the ``cltune`` subcommands."""
    p = add_command(sub, "simulate", _run_simulate, renamed=RENAMED)
    _add_gain_flags(p)
    _add_run_flags(p)
    _add_baseline_flags(p.add_argument_group("baselines"))
    add_out(p, "runs/simulate-<time>")


_GAIN = bounded_float(-GAIN_MAX, GAIN_MAX)
"""A gain from the command line: finite, within the plausibility bound of gains files."""


def _add_gain_flags(p: argparse.ArgumentParser) -> None:
    paper = CLGains()
    g = p.add_argument_group("CL gains (default: the paper's)")
    for name in GAIN_NAMES:
        g.add_argument(
            f"--{name}",
            type=_GAIN,
            default=None,
            metavar="X",
            help=f"gain {name} of the CL law (default: {getattr(paper, name):g})",
        )
    add_gains(
        p,
        "gains file (instead of the gain flags); its friction, voltage limit and nominal "
        "parameters are used unless given as flags",
        alias=True,
    )


def _add_run_flags(p: argparse.ArgumentParser) -> None:
    add_choice(
        p,
        "--controller",
        ("cl", "pfl", "lqr"),
        "the CL law, partial feedback linearisation (PFL) or LQR",
    )
    p.add_argument(
        "--params",
        type=Path,
        default=None,
        metavar="FILE",
        help="plant parameters TOML with a [parameters] table (default: Table 1)",
    )
    p.add_argument(
        "--step-deg", type=finite_float, default=50.0, metavar="DEG", help="set-point [deg]"
    )
    p.add_argument(
        "--duration", type=positive_float, default=4.0, metavar="S", help="record length [s]"
    )
    p.add_argument(
        "--dt", type=positive_float, default=1e-3, metavar="S", help="integration step [s]"
    )
    add_choice(
        p,
        "--friction",
        FRICTION_MODES,
        "CL/PFL friction handling (default: the gains file's, else compensate)",
        default=None,
    )
    p.add_argument(
        "--voltage-limit",
        type=voltage_limit,
        default=None,
        metavar="V",
        help=f"actuator clamp [V], at most {VOLTAGE_LIMIT_MAX_V:g} (default: the gains file's, "
        f"else {ACTUATOR_LIMIT_V:g})",
    )


def _add_baseline_flags(b: argparse._ArgumentGroup) -> None:
    b.add_argument(
        "--pfl-zeta", type=finite_float, default=0.6, metavar="Z", help="PFL damping ratio"
    )
    b.add_argument(
        "--pfl-omega", type=finite_float, default=6.5, metavar="W", help="PFL frequency [rad/s]"
    )
    b.add_argument(
        "--lqr-q",
        type=finite_float,
        nargs=4,
        default=list(DEFAULT_LQR_Q),
        metavar=("QA", "QT", "QAD", "QTD"),
        help="LQR state weights on alpha, theta error, alpha_dot, theta_dot",
    )
    b.add_argument(
        "--lqr-r", type=finite_float, default=DEFAULT_LQR_R, metavar="R", help="LQR input weight"
    )


@dataclasses.dataclass(frozen=True)
class _Plant:
    """What ``simulate`` runs: the CL gains, the plant, friction handling and clamp."""

    gains: CLGains
    params: FlexibleLinkParams
    friction: str
    v_max: float


def _plant_from_args(args: argparse.Namespace) -> _Plant:
    """Gains from the flags or from the gains file; ``--params``, ``--friction`` and
    ``--voltage-limit`` override the file's."""
    from tuner.control.gains_file import load_gains_file

    gain_flags = {n: getattr(args, n) for n in GAIN_NAMES if getattr(args, n) is not None}
    friction, v_max = args.friction, args.voltage_limit
    gains_file = gains_path(args, required=False)
    if gains_file is not None:
        if gain_flags:
            raise ConfigError(
                f"gains: a gains file cannot be combined with gain flags "
                f"({', '.join('--' + k for k in gain_flags)})"
            )
        loaded = load_gains_file(gains_file, require_validation=False)
        gains, params = loaded.gains, loaded.params
        friction = friction or loaded.friction
        v_max = v_max if v_max is not None else loaded.voltage_limit_V
    else:
        gains, params = CLGains(**gain_flags), FlexibleLinkParams()
    if args.params is not None:
        params = FlexibleLinkParams.from_toml(args.params)
    return _Plant(
        gains,
        params,
        friction or "compensate",
        ACTUATOR_LIMIT_V if v_max is None else v_max,
    )


def _law(args: argparse.Namespace, plant: _Plant) -> LinearLaw:
    from tuner.control.baselines import lqr_law, pfl_law
    from tuner.control.cl_law import cl_law

    if args.controller == "cl":
        return cl_law(plant.gains, plant.params, plant.friction)
    if args.controller == "pfl":
        return pfl_law(
            plant.params, zeta=args.pfl_zeta, omega_n=args.pfl_omega, friction=plant.friction
        )
    return lqr_law(plant.params, Q=args.lqr_q, R=args.lqr_r)


def _run_simulate(args: argparse.Namespace) -> ExitCode:
    """simulate a step response of the design model

    Simulate the flexible link under a controller and write metrics.json, gains.json (CL)
    and response.png.
    """
    from plant._io import atomic_write_json, check_target
    from tuner.sim.closed_loop import (
        DESIGN_MODEL_LABEL,
        SimulationSpec,
        closed_loop_poles,
        simulate,
    )

    plant = _plant_from_args(args)
    spec = SimulationSpec(
        theta_d=math.radians(args.step_deg), duration=args.duration, dt=args.dt, v_max=plant.v_max
    )
    law = _law(args, plant)
    out = out_folder(args.out, "simulate")
    names = _file_names(out)
    for name in names.values():  # before any work: no link, no device (plant._io)
        check_target(out / name, "--out")
    result = simulate(law, plant.params, spec)
    metrics = result.metrics()
    poles = closed_loop_poles(law, plant.params)
    make_out_dir(out)
    atomic_write_json(
        out / names["metrics"], {**metrics.to_dict(), "model": DESIGN_MODEL_LABEL, "spec": None}
    )
    refusal = ""
    if args.controller == "cl":
        refusal = _write_checked_gains(out / names["gains"], args, law, plant, spec, metrics)
    _save_response(out / names["response"], result, args, law, plant)
    quiet_print(
        f"model: {DESIGN_MODEL_LABEL}, {args.step_deg:g} deg step, {spec.duration:g} s, clamp "
        f"±{plant.v_max:g} V; spec: none (simulate reports the metrics, it judges no spec)"
    )
    _print_summary(law, metrics, poles)
    print_wrote(f"{out}/")
    if refusal:
        print_progress(f"cltune simulate: no gains file written: {refusal}")
        return ExitCode.GAINS_REFUSED
    return ExitCode.OK


def _write_checked_gains(
    path: Path,
    args: argparse.Namespace,
    law: LinearLaw,
    plant: _Plant,
    spec: SimulationSpec,
    metrics: StepMetrics,
) -> str:
    """The gains file of the simulated CL gains with the check of the loop that runs (not
    tuned), if a controller would load it; prints the check's verdict.

    Returns why a controller would refuse the file (nothing is written then), or ''.
    """
    from plant.errors import GainsFileError
    from tuner.control.gains_file import (
        gains_document,
        provenance,
        validate_gains_document,
        write_gains_document,
    )
    from tuner.control.gains_format import bind_validation

    config = {
        "command": "simulate",
        "step_deg": args.step_deg,
        "duration_s": spec.duration,
        "dt_s": spec.dt,
    }
    doc = gains_document(
        plant.gains,
        plant.params,
        friction=plant.friction,
        voltage_limit_V=plant.v_max,
        metrics={"nominal": metrics.to_dict(), "robust": {}},
        prov=provenance(config=config, solver_status="not tuned (simulate)"),
    )
    try:  # what load_gains_file checks, before the (longer) check of the loop that runs
        validate_gains_document(doc, where="a controller would refuse the simulated gains")
    except GainsFileError as exc:
        return str(exc)
    check = default_loop_check(law.K, plant.params)
    write_gains_document(path, bind_validation({**doc, "validation": check.record()}))
    verdict = (
        "stable on the default hold-out set and box corners"
        if check.passed
        else f"UNSTABLE, {check.reason}; {path.name} records the failed check and "
        "cltune rig will refuse it"
    )
    quiet_print(f"loop that runs ({check.model}): {verdict}")
    return ""


def _file_names(out: Path) -> dict[str, str]:
    """The names of this run's files: gains.json, metrics.json and response.png, or
    gains.new.json, metrics.new.json and response.new.png when ``out`` already holds a
    gains.json (it may be tuned: simulate replaces neither it nor the metrics and figure
    beside it, so the folder stays consistent) or a log.csv (a rig's folder, whose
    metrics.json is the rig's); says so."""
    from tuner.tuning.shipping import GAINS_FILE, NEW_GAINS_FILE

    kept = out / GAINS_FILE
    if not (kept.exists() or kept.is_symlink()):
        if not os.path.lexists(out / "log.csv"):
            return {"gains": GAINS_FILE, "metrics": "metrics.json", "response": "response.png"}
        kept = out / "log.csv"  # a rig's folder: its metrics.json is not simulate's
    new = {"gains": NEW_GAINS_FILE, "metrics": "metrics.new.json", "response": "response.new.png"}
    quiet_print(
        f"{kept} exists and is kept with its files (simulate never replaces them); this "
        f"run's files are {', '.join(new.values())}"
    )
    return new


def _save_response(
    path: Path, result: SimulationResult, args: argparse.Namespace, law: LinearLaw, plant: _Plant
) -> None:
    from tuner.plots.common import plot_response, save_figure

    parts = [law.label] + ([f"friction {plant.friction}"] if law.name != "lqr" else [])
    parts.append(f"step {args.step_deg:g} deg, limit ±{plant.v_max:g} V")
    save_figure(plot_response(result, " | ".join(parts)), path)


def _print_summary(law: LinearLaw, metrics: StepMetrics, poles: Poles) -> None:
    """The controller, K, the metrics table and the closed-loop poles, to stdout."""
    quiet_print(f"controller: {law.label}")
    quiet_print(
        "K [V/rad, V/rad, V s/rad, V s/rad] on [alpha, theta_error, alpha_dot, theta_dot]: "
        + ", ".join(f"{k:.6g}" for k in law.K)
    )
    quiet_print(format_metrics(metrics))
    quiet_print(
        "closed-loop poles (unsaturated): "
        + ", ".join(
            f"{s.real:.3f}{s.imag:+.3f}j (zeta {z:.3f})"
            for s, z in zip(poles.poles, poles.zeta, strict=True)
            if s.imag >= 0
        )
    )


def default_loop_check(K: Any, params: FlexibleLinkParams, loop: Any = None) -> Any:
    """The shipping check of the default study (sampled loop, its hold-out set and box
    corners around ``params``) for a gain row: what ``tune`` records in gains.json.
    ``loop`` (a :class:`~tuner.sim.sampled_loop.LoopModel`) replaces the study's loop."""
    from tuner.sim.sampled_loop import discretise_sets, stability_check
    from tuner.tuning.config import load_tune_config

    cfg = load_tune_config()
    loop = cfg.loop if loop is None else loop
    box = dataclasses.replace(cfg.box, nominal=params)
    holdout = box.sample_scenarios(cfg.holdout_samples, seed=cfg.holdout_seed, method=cfg.sampler)
    sets = discretise_sets(loop, {"holdout": holdout, "corners": box.vertex_scenarios()})
    return stability_check(K, loop, sets, box=box.to_spec())
