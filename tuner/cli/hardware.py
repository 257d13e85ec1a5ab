"""Hardware subcommands of ``cltune``: ``rig`` (run gains on a rig) and ``identify``.

``tuner.cli`` calls :func:`add_commands` when this module exists. Bad input raises
:class:`plant.errors.ConfigError` naming the flag and the rule, which ``cltune`` prints as one
line with exit code 2, before anything touches a rig; so is a gains file whose recorded
validation on the loop that runs is missing or failed, unless ``--accept-unvalidated`` is
given. A run that starts ends with the runner's exit code (0 completed and settled, 3 limit,
4 missed deadlines, 5 fault, 6 not settled or limit cycle, 130 interrupted).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from plant.errors import ConfigError
from plant.hifi_sim import HifiSpec
from plant.parameters import FlexibleLinkParams
from plant.rig import QuanserRig, Rig, SimulatedRig
from plant.sensors import SensorSpec
from tuner.cli import _check_out_dir, _finite_float, default_out_dir
from tuner.control.gains_file import LoadedGains, load_gains_file
from tuner.hardware.runner import EXPERIMENTS, LIMIT_CYCLE_WINDOW_S, RunSpec, run_rig

__all__ = ["add_commands"]

RUN_FLAGS = {
    "rate_hz": "--rate",
    "duration": "--duration",
    "theta_d": "--step-deg",
    "experiment": "--experiment",
    "pulse_V": "--pulse-volts",
    "pulse_width": "--pulse-width",
    "pulse_period": "--pulse-period",
    "pulse_start": "--pulse-start",
    "alpha_limit": "--alpha-limit-deg",
    "theta_limit": "--theta-limit-deg",
    "max_deadline_misses": "--max-misses",
    "filter_cutoff": "--filter-hz",
    "filter_damping": "--filter-damping",
}
"""RunSpec field -> command-line flag, so errors name what the user typed."""

SIM_FLAGS = {
    "real_time": "--real-time",
    "sim_params": "--sim-params",
    "modes": "--modes",
    "modal_damping": "--modal-damping",
    "seed": "--seed",
    "ideal_sensors": "--ideal-sensors",
    "coulomb": "--coulomb",
    "inductance": "--inductance",
    "output_delay_samples": "--output-delay-samples",
}
QUANSER_FLAGS = {
    "board": "--board",
    "board_id": "--board-id",
    "encoder_channel": "--encoder-channel",
    "gauge_channel": "--gauge-channel",
    "motor_channel": "--motor-channel",
    "amplifier_gain": "--amplifier-gain",
    "encoder_sign": "--encoder-sign",
    "gauge_sign": "--gauge-sign",
}


def _renamed(exc: ConfigError, names: dict[str, str]) -> ConfigError:
    field, sep, rule = str(exc).partition(": ")
    return ConfigError(f"{names[field]}: {rule}") if sep and field in names else exc


def _add_rig(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "rig",
        help="run gains on a rig (simulated or Quanser) with safety limits and a log",
        description="Run a gains file on a rig at a fixed rate: V = clip(K . e, +-V_max), "
        "velocities from derivative filters, stop on tip-deflection / hub-angle limits and on "
        "missed deadlines, 0 V on every exit. Writes log.csv, metrics.json and compare.png "
        "(measured vs the sampled 3-mode loop prediction). A step run is settled only if the "
        "tip stays inside the 2 % band for 0.5 s before the end; otherwise its verdict is "
        f"'not settled', or 'limit cycle' when the last {LIMIT_CYCLE_WINDOW_S:g} s still "
        "oscillates with the voltage saturated more than 10 % of it.",
        epilog="Exit codes: 0 completed (a step run also settled); 2 bad input, or a gains "
        "file without a passed validation (see --accept-unvalidated), nothing run; 3 a "
        "safety limit tripped; 4 missed-deadline budget exceeded; 5 rig fault; 6 step not "
        "settled or limit cycle; 130 interrupted (Ctrl-C or SIGTERM).",
    )
    p.add_argument("--backend", choices=("sim", "quanser"), required=True)
    p.add_argument("--gains", type=Path, required=True, metavar="FILE", help="gains file (JSON)")
    p.add_argument(
        "--accept-unvalidated",
        action="store_true",
        help="run a gains file whose recorded validation on the sampled N-mode loop is "
        "missing or failed (refused by default: such gains may be unstable on the rig)",
    )
    p.add_argument("--duration", type=_finite_float, default=4.0, metavar="S", help="[s]")
    p.add_argument("--rate", type=_finite_float, default=1000.0, metavar="HZ", help="[Hz]")
    p.add_argument("--step-deg", type=_finite_float, default=50.0, metavar="D", help="[deg]")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="default runs/rig-<time>")
    e = p.add_argument_group("experiment")
    e.add_argument(
        "--experiment",
        choices=EXPERIMENTS,
        default="step",
        help="step: closed-loop step (default); pulse: open-loop voltage doublets with 0 V "
        "free-oscillation segments, for `cltune identify`",
    )
    e.add_argument("--pulse-volts", type=_finite_float, default=1.5, metavar="V")
    e.add_argument("--pulse-width", type=_finite_float, default=0.1, metavar="S")
    e.add_argument("--pulse-period", type=_finite_float, default=1.0, metavar="S")
    e.add_argument("--pulse-start", type=_finite_float, default=0.2, metavar="S")
    s = p.add_argument_group("safety and filters")
    s.add_argument("--alpha-limit-deg", type=_finite_float, default=20.0, metavar="D")
    s.add_argument("--theta-limit-deg", type=_finite_float, default=100.0, metavar="D")
    s.add_argument("--max-misses", type=int, default=50, metavar="N", help="missed-deadline budget")
    s.add_argument(
        "--filter-hz", type=_finite_float, default=50.0, metavar="HZ", help="derivative filter"
    )
    s.add_argument("--filter-damping", type=_finite_float, default=0.9, metavar="Z")
    g = p.add_argument_group("simulated rig (--backend sim)")
    g.add_argument("--real-time", action="store_true", default=None, help="pace by the wall clock")
    g.add_argument(
        "--sim-params",
        type=Path,
        default=None,
        metavar="FILE",
        help="parameters TOML of the simulated plant (default: the gains file's nominal)",
    )
    g.add_argument("--modes", type=int, default=None, metavar="N", help="assumed modes (3)")
    g.add_argument("--modal-damping", type=_finite_float, default=None, metavar="Z")
    g.add_argument("--seed", type=int, default=None, metavar="S", help="sensor noise seed")
    g.add_argument("--ideal-sensors", action="store_true", default=None)
    g.add_argument("--coulomb", type=_finite_float, default=None, metavar="NM")
    g.add_argument("--inductance", type=_finite_float, default=None, metavar="H")
    g.add_argument("--output-delay-samples", type=int, default=None, choices=(0, 1))
    q = p.add_argument_group("Quanser rig (--backend quanser)")
    q.add_argument("--board", default=None, metavar="TYPE", help="HIL board type (q2_usb)")
    q.add_argument("--board-id", default=None, metavar="ID", help="board identifier (0)")
    q.add_argument("--encoder-channel", type=int, default=None, metavar="CH")
    q.add_argument("--gauge-channel", type=int, default=None, metavar="CH")
    q.add_argument("--motor-channel", type=int, default=None, metavar="CH")
    q.add_argument("--amplifier-gain", type=_finite_float, default=None, metavar="G")
    q.add_argument("--encoder-sign", type=int, default=None, choices=(1, -1))
    q.add_argument("--gauge-sign", type=int, default=None, choices=(1, -1))
    p.set_defaults(func=_run_rig)


def _run_spec(args: argparse.Namespace) -> RunSpec:
    try:
        return RunSpec(
            rate_hz=args.rate,
            duration=args.duration,
            theta_d=math.radians(args.step_deg),
            experiment=args.experiment,
            pulse_V=args.pulse_volts,
            pulse_width=args.pulse_width,
            pulse_period=args.pulse_period,
            pulse_start=args.pulse_start,
            alpha_limit=math.radians(args.alpha_limit_deg),
            theta_limit=math.radians(args.theta_limit_deg),
            max_deadline_misses=args.max_misses,
            filter_cutoff=2.0 * math.pi * args.filter_hz,
            filter_damping=args.filter_damping,
        )
    except ConfigError as exc:
        raise _renamed(exc, RUN_FLAGS) from None


def _refuse_other_backend(args: argparse.Namespace) -> None:
    other = QUANSER_FLAGS if args.backend == "sim" else SIM_FLAGS
    given = [flag for dest, flag in other.items() if getattr(args, dest) is not None]
    if given:
        owner = "quanser" if args.backend == "sim" else "sim"
        raise ConfigError(
            f"{given[0]}: applies to --backend {owner} only, got --backend {args.backend}"
        )


def _sim_rig(args: argparse.Namespace, loaded: LoadedGains, spec: RunSpec) -> SimulatedRig:
    params = (
        FlexibleLinkParams.from_toml(args.sim_params)
        if args.sim_params is not None
        else loaded.params
    )
    changes: dict[str, Any] = {"rate_hz": spec.rate_hz}
    for dest, field in (
        ("modes", "n_modes"),
        ("modal_damping", "modal_damping"),
        ("seed", "seed"),
        ("coulomb", "coulomb_Nm"),
        ("inductance", "motor_inductance_H"),
    ):
        if getattr(args, dest) is not None:
            changes[field] = getattr(args, dest)
    if args.ideal_sensors:
        changes["sensors"] = SensorSpec.ideal()
    try:
        hifi = HifiSpec(**changes)
    except ConfigError as exc:
        names = {
            "n_modes": "--modes",
            "modal_damping": "--modal-damping",
            "seed": "--seed",
            "coulomb_Nm": "--coulomb",
            "motor_inductance_H": "--inductance",
        }
        raise _renamed(exc, names) from None
    delay = (args.output_delay_samples or 0) * spec.period
    return SimulatedRig(params, spec=hifi, real_time=bool(args.real_time), output_delay_s=delay)


def _quanser_rig(args: argparse.Namespace, loaded: LoadedGains) -> QuanserRig:
    kwargs: dict[str, Any] = {"L_link": loaded.params.L_link}
    for dest, key in (
        ("board", "board_type"),
        ("board_id", "board_id"),
        ("encoder_channel", "encoder_channel"),
        ("gauge_channel", "gauge_channel"),
        ("motor_channel", "motor_channel"),
        ("amplifier_gain", "amplifier_gain"),
        ("encoder_sign", "encoder_sign"),
        ("gauge_sign", "gauge_sign"),
    ):
        if getattr(args, dest) is not None:
            kwargs[key] = getattr(args, dest)
    try:
        return QuanserRig(**kwargs)
    except ConfigError as exc:
        names = {
            "board_type": "--board",
            "board_id": "--board-id",
            "encoder_channel": "--encoder-channel",
            "gauge_channel": "--gauge-channel",
            "motor_channel": "--motor-channel",
            "amplifier_gain": "--amplifier-gain",
        }
        raise _renamed(exc, names) from None


def _run_rig(args: argparse.Namespace) -> int:
    _refuse_other_backend(args)
    loaded = load_gains_file(args.gains, require_validation=not args.accept_unvalidated)
    spec = _run_spec(args)
    if spec.experiment == "pulse" and spec.pulse_V > loaded.voltage_limit_V:
        raise ConfigError(
            f"--pulse-volts: must not exceed the gains file's voltage_limit_V "
            f"{loaded.voltage_limit_V:g} V, got {spec.pulse_V:g}"
        )
    out = _check_out_dir(args.out or default_out_dir("rig"))
    rig: Rig = _sim_rig(args, loaded, spec) if args.backend == "sim" else _quanser_rig(args, loaded)
    result = run_rig(
        rig,
        loaded,
        spec,
        out,
        progress=lambda msg: print(msg, file=sys.stderr, flush=True),
        header_extra={"command": " ".join(["cltune", *sys.argv[1:]]) if sys.argv else ""},
    )
    print(result.summary())
    print(f"wrote {out}/")
    if result.exit_code != 0:
        print(f"cltune rig: {result.status}: {result.message}", file=sys.stderr)
    return result.exit_code


def _add_identify(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "identify",
        help="identify K_st, link damping, motor constant and hub friction from a rig log",
        description="Estimate the link stiffness and damping (CasADi least squares with the "
        "hub angle as input, and the free-oscillation log decrement of a pulse log) and the "
        "motor constant K_t = K_m and viscous friction B_eq (output-error fit of the hub) "
        "from a `cltune rig` log; write a parameters TOML for `cltune tune --params`.",
    )
    p.add_argument("log", type=Path, help="log.csv written by `cltune rig`")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="FILE",
        help="parameters TOML to write (default: params.toml beside the log)",
    )
    p.add_argument(
        "--params",
        type=Path,
        default=None,
        metavar="FILE",
        help="base parameters TOML for the fixed values (default: the log's nominal ones)",
    )
    p.add_argument(
        "--stiffness-from",
        choices=("lsq", "logdec"),
        default="lsq",
        help="which K_st estimate to write (default lsq)",
    )
    p.set_defaults(func=_run_identify)


def _run_identify(args: argparse.Namespace) -> int:
    from tuner.hardware.identify import run_identify

    out = args.out if args.out is not None else args.log.parent / "params.toml"
    if out.exists() and out.is_dir():
        raise ConfigError(f"--out: {out} is a folder; give a file name such as params.toml")
    try:
        _check_out_dir(out.parent)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("--out: ", "--out: folder ", 1)) from None
    result, toml_path, json_path = run_identify(
        args.log, out, params_file=args.params, stiffness_source=args.stiffness_from
    )
    print(result.report())
    print(f"wrote {toml_path} and {json_path}")
    print(f"next: cltune tune --params {toml_path}")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``rig`` and ``identify`` to the ``cltune`` subcommands."""
    _add_rig(sub)
    _add_identify(sub)
