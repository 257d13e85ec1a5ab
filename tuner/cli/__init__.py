"""The ``cltune`` command line.

Every error the user can cause ends the program with a non-zero exit code and one line on
stderr naming the field and the rule; outputs are written atomically.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import importlib.util
import math
import os
import sys
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path
from typing import Any, NoReturn

from plant._io import atomic_write_json
from plant.errors import CltuneError, ConfigError
from plant.parameters import FlexibleLinkParams
from tuner.control.baselines import DEFAULT_LQR_Q, DEFAULT_LQR_R, lqr_law, pfl_law
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import load_gains_file, provenance, write_gains_file
from tuner.control.linear_law import FRICTION_MODES, LinearLaw
from tuner.plots.common import plot_response, save_figure
from tuner.sim.closed_loop import SimulationSpec, closed_loop_poles, simulate
from tuner.sim.metrics import StepMetrics

__all__ = ["main"]

EXIT_ERROR = 2

METRIC_ROWS: tuple[tuple[str, str, str], ...] = (
    ("settling_time_s", "settling time (2% band)", "s"),
    ("overshoot_pct", "overshoot", "%"),
    ("peak_tip_deflection_deg", "peak tip deflection |alpha|", "deg"),
    ("peak_command_V", "peak commanded voltage", "V"),
    ("saturated_fraction", "fraction of time saturated", "-"),
    ("iae", "IAE of tip error", "rad s"),
    ("ise", "ISE of tip error", "rad^2 s"),
    ("itae", "ITAE of tip error", "rad s^2"),
)


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_ERROR, f"{self.prog}: error: {message}\n")


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def _check_out_dir(out: Path) -> Path:
    """Refuse an ``--out`` that cannot become a folder, before any work is done."""
    for parent in (out, *out.parents):
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"--out: {parent} exists and is not a folder")
            if not os.access(parent, os.W_OK):
                raise ConfigError(f"--out: {parent} is not writable")
            break
    return out


def _make_out_dir(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out: cannot create folder {out} ({exc.strerror})") from None


def default_out_dir(command: str) -> Path:
    """``runs/<command>-<UTC timestamp>`` under the current folder (git-ignored)."""
    return Path("runs") / f"{command}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"


def format_metrics(metrics: StepMetrics) -> str:
    """The metrics as an aligned text table."""
    d = metrics.to_dict()
    width = max(len(label) for _, label, _ in METRIC_ROWS)
    lines = [f"{'metric':<{width}}  {'value':>12}  unit", "-" * (width + 22)]
    for key, label, unit in METRIC_ROWS:
        v = d[key]
        text = "inf (not settled)" if v == math.inf else f"{v:12.4f}"
        lines.append(f"{label:<{width}}  {text:>12}  {unit}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- simulate
SPEC_FLAGS = {
    "theta_d": "--step-deg",
    "duration": "--duration",
    "dt": "--dt",
    "v_max": "--voltage-limit",
}


def _spec_from_flags(step_deg: float, duration: float, dt: float, v_max: float) -> SimulationSpec:
    """A SimulationSpec whose errors name the command-line flag rather than the field."""
    try:
        return SimulationSpec(theta_d=math.radians(step_deg), duration=duration, dt=dt, v_max=v_max)
    except ConfigError as exc:
        field, _, rule = str(exc).partition(": ")
        raise ConfigError(f"{SPEC_FLAGS.get(field, field)}: {rule}") from None


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate a step response of the design model",
        description="Simulate the flexible link under a controller and write "
        "metrics.json, gains.json (CL) and response.png.",
    )
    g = p.add_argument_group("CL gains (default: the paper's 108, -100, 101, 30, 0.2)")
    for name in ("a1", "a2", "a3", "epsilon", "c0"):
        g.add_argument(f"--{name}", type=_finite_float, default=None, metavar="X")
    g.add_argument(
        "--gains",
        type=Path,
        default=None,
        metavar="FILE",
        help="gains file (instead of the gain flags); its friction, voltage "
        "limit and nominal parameters are used unless given as flags",
    )
    p.add_argument("--controller", choices=("cl", "pfl", "lqr"), default="cl")
    p.add_argument(
        "--params",
        type=Path,
        default=None,
        metavar="FILE",
        help="plant parameters TOML with a [parameters] table (default Table 1)",
    )
    p.add_argument("--step-deg", type=_finite_float, default=50.0, help="set-point [deg]")
    p.add_argument("--duration", type=_finite_float, default=4.0, help="record length [s]")
    p.add_argument("--dt", type=_finite_float, default=1e-3, help="integration step [s]")
    p.add_argument(
        "--friction",
        choices=FRICTION_MODES,
        default=None,
        help="CL/PFL friction handling (default compensate)",
    )
    p.add_argument(
        "--voltage-limit",
        type=_finite_float,
        default=None,
        metavar="V",
        help="actuator clamp [V] (default 4.2)",
    )
    p.add_argument("--pfl-zeta", type=_finite_float, default=0.6)
    p.add_argument("--pfl-omega", type=_finite_float, default=6.5, help="[rad/s]")
    p.add_argument(
        "--lqr-q",
        type=_finite_float,
        nargs=4,
        default=list(DEFAULT_LQR_Q),
        metavar=("QA", "QT", "QAD", "QTD"),
    )
    p.add_argument("--lqr-r", type=_finite_float, default=DEFAULT_LQR_R)
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="output folder (default runs/simulate-<time>)",
    )
    p.set_defaults(func=_run_simulate)


def _run_simulate(args: argparse.Namespace) -> int:
    gain_flags = {
        n: getattr(args, n)
        for n in ("a1", "a2", "a3", "epsilon", "c0")
        if getattr(args, n) is not None
    }
    friction, v_max = args.friction, args.voltage_limit
    if args.gains is not None:
        if gain_flags:
            raise ConfigError(
                f"--gains: cannot be combined with gain flags "
                f"({', '.join('--' + k for k in gain_flags)})"
            )
        loaded = load_gains_file(args.gains, require_validation=False)
        gains, params = loaded.gains, loaded.params
        friction = friction or loaded.friction
        v_max = v_max if v_max is not None else loaded.voltage_limit_V
    else:
        gains = CLGains(**gain_flags)
        params = FlexibleLinkParams()
    if args.params is not None:
        params = FlexibleLinkParams.from_toml(args.params)
    friction = friction or "compensate"
    v_max = 4.2 if v_max is None else v_max
    spec = _spec_from_flags(args.step_deg, args.duration, args.dt, v_max)
    law: LinearLaw
    if args.controller == "cl":
        law = cl_law(gains, params, friction)
    elif args.controller == "pfl":
        law = pfl_law(params, zeta=args.pfl_zeta, omega_n=args.pfl_omega, friction=friction)
    else:
        law = lqr_law(params, Q=args.lqr_q, R=args.lqr_r)

    out = _check_out_dir(args.out or default_out_dir("simulate"))
    result = simulate(law, params, spec)
    metrics = result.metrics()
    poles = closed_loop_poles(law, params)
    _make_out_dir(out)
    atomic_write_json(out / "metrics.json", metrics.to_dict())
    if args.controller == "cl":
        config = {
            "command": "simulate",
            "step_deg": args.step_deg,
            "duration_s": spec.duration,
            "dt_s": spec.dt,
        }
        check = default_loop_check(law.K, params)
        write_gains_file(
            out / "gains.json",
            gains,
            params,
            friction=friction,
            voltage_limit_V=v_max,
            metrics={"nominal": metrics.to_dict(), "robust": {}},
            prov=provenance(config=config, solver_status="not tuned (simulate)"),
            validation=check.record(),
        )
        print(
            f"loop that runs ({check.model}): "
            + (
                "stable on the default hold-out set and box corners"
                if check.passed
                else f"UNSTABLE, {check.reason}; gains.json records the failed check and "
                "cltune rig will refuse it"
            )
        )
    parts = [law.label] + ([f"friction {friction}"] if law.name != "lqr" else [])
    parts.append(f"step {args.step_deg:g} deg, limit ±{v_max:g} V")
    save_figure(plot_response(result, " | ".join(parts)), out / "response.png")

    print(f"controller: {law.label}")
    print(
        "K [V/rad, V/rad, V s/rad, V s/rad] on [alpha, theta_error, alpha_dot, theta_dot]: "
        + ", ".join(f"{k:.6g}" for k in law.K)
    )
    print(format_metrics(metrics))
    print(
        "closed-loop poles (unsaturated): "
        + ", ".join(
            f"{s.real:.3f}{s.imag:+.3f}j (zeta {z:.3f})"
            for s, z in zip(poles.poles, poles.zeta, strict=True)
            if s.imag >= 0
        )
    )
    print(f"wrote {out}/")
    return 0


def default_loop_check(K: Any, params: FlexibleLinkParams) -> Any:
    """The shipping check of the default study (sampled loop, its hold-out set and box
    corners around ``params``) for a gain row: what ``tune`` records in gains.json."""
    from tuner.sim.sampled_loop import discretise_sets, stability_check
    from tuner.tuning.config import load_tune_config

    cfg = load_tune_config()
    box = dataclasses.replace(cfg.box, nominal=params)
    holdout = box.sample_scenarios(cfg.holdout_samples, seed=cfg.holdout_seed, method=cfg.sampler)
    sets = discretise_sets(cfg.loop, {"holdout": holdout, "corners": box.vertex_scenarios()})
    return stability_check(K, cfg.loop, sets)


# --------------------------------------------------------------------------- tune
def _add_tune(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune",
        help="tune the CL gains robustly (the main job; no arguments = embedded default study)",
        description="Tune the CL gains over sampled plant scenarios on the loop that runs "
        "and write gains.json, metrics.json, report.md and figures. Default objective: the "
        "shortest worst-case settling time that meets the [spec] table (overshoot, peak "
        "deflection, both step sizes, the 4.2 V clamp).",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="study TOML overlaying the embedded default (see tuner/tuning/default_study.toml)",
    )
    p.add_argument(
        "--params",
        type=Path,
        default=None,
        metavar="FILE",
        help="nominal plant parameters TOML with a [parameters] table",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="output folder (default runs/tune-<time>)",
    )
    p.add_argument("--mode", choices=("epsilon,c0", "all"), default=None)
    p.add_argument(
        "--objective",
        choices=("spec", "weighted"),
        default=None,
        help="spec (default: fastest settling meeting the specification) or weighted (the "
        "[objective] surrogates; implied by --model design)",
    )
    p.add_argument(
        "--overshoot-max",
        type=float,
        default=None,
        metavar="PCT",
        help="spec: largest overshoot [%%] (default 5)",
    )
    p.add_argument(
        "--peak-alpha-max",
        type=float,
        default=None,
        metavar="DEG",
        help="spec: largest tip deflection, gauge and true [deg] (default 6)",
    )
    p.add_argument(
        "--settling-max",
        type=float,
        default=None,
        metavar="S",
        help="spec: upper limit on the settling time [s] (default none: only minimised)",
    )
    p.add_argument(
        "--steps",
        type=str,
        default=None,
        metavar="DEG[,DEG...]",
        help="spec: step sizes the gains must serve [deg] (default 50,30)",
    )
    p.add_argument("--aggregate", choices=("mean", "worst", "cvar"), default=None)
    p.add_argument("--scenarios", type=int, default=None, metavar="N")
    p.add_argument("--seed", type=int, default=None, metavar="S")
    p.add_argument(
        "--model",
        choices=("sampled", "design"),
        default=None,
        help="model the optimiser tunes on: sampled (default: the 3-mode loop that runs on "
        "the rig) or design (the paper's continuous one-mode model); gains ship only if "
        "they pass the sampled-loop check either way",
    )
    p.set_defaults(func=_run_tune)


def _run_tune(args: argparse.Namespace) -> int:
    from tuner.tuning.config import load_tune_config
    from tuner.tuning.job import run_tune_job

    overrides = {
        "tune": {
            k: v
            for k, v in (
                ("mode", args.mode),
                ("aggregate", args.aggregate),
                ("scenarios", args.scenarios),
                ("seed", args.seed),
            )
            if v is not None
        },
        **({"loop": {"model": args.model}} if args.model else {}),
    }
    objective = args.objective or ("weighted" if args.model == "design" else None)
    if objective:
        overrides["tune"]["objective"] = objective
    spec = {
        k: v
        for k, v in (
            ("overshoot_pct_max", args.overshoot_max),
            ("peak_alpha_deg_max", args.peak_alpha_max),
            ("settling_s_max", args.settling_max),
        )
        if v is not None
    }
    if args.steps is not None:
        try:
            spec["steps_deg"] = [float(v) for v in args.steps.split(",")]
        except ValueError:
            raise ConfigError(
                f"--steps: expected step sizes in deg separated by commas, got {args.steps!r}"
            ) from None
    if spec:
        overrides["spec"] = spec
    cfg = load_tune_config(args.config, overrides=overrides, params_file=args.params)
    out = _check_out_dir(args.out or default_out_dir("tune"))
    outcome = run_tune_job(cfg, out, progress=lambda msg: print(msg, file=sys.stderr, flush=True))
    print(outcome.summary)
    print(f"wrote {out}/" + ("" if outcome.gains_written else " (gains.json not written)"))
    return outcome.exit_code


# --------------------------------------------------------------------------- study
def _add_study(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "study",
        help="run a study folder (studies/NAME)",
        description="Run a study: a folder with config.toml and README.md.",
    )
    p.add_argument("name", help="study name under studies/ (e.g. paper_sweeps) or a folder")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="output folder (default runs/study-NAME-<time>)",
    )
    p.set_defaults(func=_run_study)


def _run_study(args: argparse.Namespace) -> int:
    from tuner.analysis.studies import run_study

    out = _check_out_dir(args.out or default_out_dir(f"study-{Path(args.name).name}"))
    summary = run_study(args.name, out, progress=lambda msg: print(msg, file=sys.stderr))
    print(summary)
    print(f"wrote {out}/")
    return 0


# --------------------------------------------------------------------------- main
_COMMAND_MODULES: tuple[str, ...] = ("tuner.cli.analysis", "tuner.cli.hardware")
"""Modules with ``add_commands(subparsers)``; each adds its subcommands to ``cltune``."""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``cltune``."""
    parser = _Parser(
        prog="cltune",
        description="Optimisation-based tuning of the Controlled-Lagrangian "
        "controller of a flexible link (Quanser SRV02 + flexible link).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    _add_tune(sub)
    _add_simulate(sub)
    _add_study(sub)
    for module in _COMMAND_MODULES:  # analysis and hardware commands live in their own modules
        if importlib.util.find_spec(module) is not None:
            importlib.import_module(module).add_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cltune`` console script; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except CltuneError as exc:
        print(f"cltune {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as exc:  # a file system refusal we did not foresee: still one line
        print(f"cltune {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"cltune {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
