"""Hardware subcommands of ``cltune``: ``rig`` (run gains on a rig) and ``identify``.

Bad input raises :class:`plant.errors.ConfigError` naming the flag and the rule, which
``cltune`` prints as one line with exit code 2, before anything touches a rig; so is a gains
file whose recorded validation on the loop that runs is missing or failed, unless
``--accept-unvalidated`` is given. A run that starts ends with the exit code of its status
(:data:`~tuner.cli._common.RIG_EXIT`: 0 completed and settled, 5 fault, 6 not settled or
limit cycle, 7 record not completed in the out folder, 12 limit, 13 missed deadlines, 130
interrupted). The gains file, the runner and the identification are imported by the
handlers, so that ``--help`` loads neither CasADi nor cvxpy.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from plant.errors import ConfigError
from plant.hifi_sim import HifiSpec
from plant.parameters import ACTUATOR_LIMIT_V, PARAMS_TOML_HEADER, FlexibleLinkParams
from plant.rig import QuanserRig, Rig, SimulatedRig
from plant.sensors import SensorSpec
from tuner.cli._common import (
    RIG_EXIT,
    ExitCode,
    add_choice,
    add_command,
    add_gains,
    add_out,
    add_seed,
    check_out_dir,
    check_out_file,
    finite_float,
    gains_path,
    out_folder,
    positive_float,
    print_result,
    print_wrote,
    progress_lines,
    quiet_print,
    whole_number,
)
from tuner.hardware.experiment import (
    EXPERIMENTS,
    LIMIT_CYCLE_WINDOW_S,
    WATCHDOG_MIN_S,
    WATCHDOG_PERIODS,
    RunSpec,
)

if TYPE_CHECKING:
    from tuner.control.gains_file import LoadedGains

__all__ = ["add_commands"]

SIM_FIELDS = {
    "modes": "n_modes",
    "modal_damping": "modal_damping",
    "seed": "seed",
    "coulomb": "coulomb_Nm",
    "inductance": "motor_inductance_H",
}
"""Flag (dest) -> :class:`plant.hifi_sim.HifiSpec` field of the simulated rig."""
SIM_ONLY = (
    "real_time",
    "sim_params",
    *SIM_FIELDS,
    "ideal_sensors",
    "output_delay_samples",
    "board_file",
)
"""The flags (dests) of ``--backend sim`` only."""
QUANSER_FIELDS = {
    "board": "board_type",
    "board_id": "board_id",
    "encoder_channel": "encoder_channel",
    "gauge_channel": "gauge_channel",
    "motor_channel": "motor_channel",
    "amplifier_gain": "amplifier_gain",
    "encoder_sign": "encoder_sign",
    "gauge_sign": "gauge_sign",
}
"""Flag (dest) -> :class:`plant.rig.QuanserRig` argument; all of ``--backend quanser`` only."""


_E = ExitCode


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


RENAMED = {
    "rate_hz": "--rate",
    "theta_d": "--step-deg",
    "pulse_V": "--pulse-volts",
    "alpha_limit": "--alpha-limit-deg",
    "theta_limit": "--theta-limit-deg",
    "max_deadline_misses": "--max-misses",
    "filter_cutoff": "--filter-hz",
    **{
        field: _flag(dest)
        for dest, field in {**SIM_FIELDS, **QUANSER_FIELDS}.items()
        if field != dest
    },
}
"""RunSpec, HifiSpec and QuanserRig field -> flag of ``rig`` where the names differ."""


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``rig`` and ``identify`` to the ``cltune`` subcommands."""
    _add_rig(sub)
    _add_identify(sub)


# --------------------------------------------------------------------------- rig
RIG_DESCRIPTION = (
    "Run a gains file on a rig at a fixed rate: V = clip(K . e, +-V_max), velocities from "
    "derivative filters, stop on tip-deflection / hub-angle limits and on missed deadlines, "
    "0 V on every exit. Writes log.csv, metrics.json and compare.png (measured vs the sampled "
    "3-mode loop prediction). A step run is settled only if the tip stays inside the 2 % band "
    "for 0.5 s before the end; otherwise its verdict is 'not settled', or 'limit cycle' when "
    f"the last {LIMIT_CYCLE_WINDOW_S:g} s still oscillates with the voltage saturated more "
    "than 10 % of it."
)
"""The description of ``cltune rig --help``."""
RIG_EPILOG = (
    f"Exit codes: 0 completed (a step run also settled); {_E.ERROR} bad input, or a gains "
    "file without a passed validation (see --accept-unvalidated), nothing run; "
    f"{_E.RIG_FAULT} rig fault; {_E.NOT_SETTLED} step not settled or limit cycle; "
    f"{_E.RECORD_ELSEWHERE} the rig ran but its record could not be completed in the out "
    f"folder: it is in the rescue folder named on stderr; {_E.LIMIT_TRIPPED} a safety limit "
    f"tripped; {_E.DEADLINE_MISSED} missed-deadline budget exceeded; {_E.INTERRUPTED} "
    "interrupted (Ctrl-C, SIGTERM, SIGHUP, SIGQUIT or SIGUSR1: 0 V at the next tick, the log "
    "kept)."
)
"""The exit codes of ``cltune rig`` (:data:`~tuner.cli._common.RIG_EXIT`), its help's end."""


def _add_rig(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub, "rig", _run_rig, renamed=RENAMED, description=RIG_DESCRIPTION, epilog=RIG_EPILOG
    )
    add_choice(
        p,
        "--backend",
        ("sim", "quanser"),
        "sim: the simulated high-fidelity rig; quanser: a Quanser HIL board",
        required=True,
    )
    add_gains(p, "the gains file (JSON) to run", alias=True)
    p.add_argument(
        "--accept-unvalidated",
        action="store_true",
        help="run a gains file whose recorded validation on the sampled N-mode loop is "
        "missing or failed (refused by default: such gains may be unstable on the rig)",
    )
    _add_numbers(p, _RUN_FLAGS)
    add_out(p, "runs/rig-<time>")
    _add_experiment_flags(p.add_argument_group("experiment"))
    _add_safety_flags(
        p.add_argument_group(
            "safety and filters",
            "The command is clamped at the gains file's voltage limit (voltage_limit_V, "
            f"{ACTUATOR_LIMIT_V:g} V by default) before it is written; the board's watchdog, "
            f"armed when sampling starts, sets the motor to 0 V when no write comes for "
            f"{WATCHDOG_PERIODS} sample periods (at least {WATCHDOG_MIN_S * 1e3:g} ms: the "
            "program stalled or was killed); every exit (end, limit, misses, fault, Ctrl-C) "
            "writes 0 V.",
        )
    )
    _add_sim_flags(p.add_argument_group("simulated rig (--backend sim)"))
    _add_quanser_flags(p.add_argument_group("Quanser rig (--backend quanser)"))


_RUN_FLAGS: tuple[tuple[str, Any, float | None, str, str], ...] = (
    ("--duration", positive_float, 4.0, "S", "record length [s]"),
    (
        "--rate",
        positive_float,
        None,
        "HZ",
        "loop rate [Hz] (default: the gains file's sampling.rate_hz)",
    ),
    ("--step-deg", finite_float, 50.0, "D", "set-point [deg]"),
)
"""Flag, type, default, metavar and help of the numbers that make the RunSpec."""
_PULSE_FLAGS: tuple[tuple[str, Any, float, str, str], ...] = (
    ("--pulse-volts", positive_float, 1.5, "V", "pulse: doublet amplitude [V]"),
    ("--pulse-width", positive_float, 0.1, "S", "pulse: width of each half of a doublet [s]"),
    ("--pulse-period", positive_float, 1.0, "S", "pulse: time from one doublet to the next [s]"),
    ("--pulse-start", finite_float, 0.2, "S", "pulse: first doublet [s]"),
)
_SAFETY_FLAGS: tuple[tuple[str, Any, float | None, str, str], ...] = (
    (
        "--alpha-limit-deg",
        positive_float,
        20.0,
        "D",
        f"tip-deflection limit: the run stops (0 V, exit {_E.LIMIT_TRIPPED}) at the first "
        "sample with "
        "|alpha| above it [deg]",
    ),
    (
        "--theta-limit-deg",
        positive_float,
        100.0,
        "D",
        f"hub-angle limit: the run stops (0 V, exit {_E.LIMIT_TRIPPED}) at the first sample "
        "with |theta| above it [deg]",
    ),
    (
        "--max-misses",
        whole_number(),
        50,
        "N",
        "missed-deadline budget: an iteration that ends after the next tick is a miss (the "
        "loop skips to the next tick ahead); more than N misses stop the run (0 V, exit "
        f"{_E.DEADLINE_MISSED})",
    ),
    (
        "--filter-hz",
        positive_float,
        None,
        "HZ",
        "derivative filter cutoff [Hz] (default: the gains file's derivative_filter.cutoff_hz)",
    ),
    (
        "--filter-damping",
        positive_float,
        None,
        "Z",
        "derivative filter damping ratio (default: the gains file's derivative_filter.damping)",
    ),
)
_SIM_NUMBERS: tuple[tuple[str, Any, str, str], ...] = (
    ("modes", whole_number(), "N", "assumed modes"),
    ("modal_damping", finite_float, "Z", "damping ratio of every link mode"),
    ("coulomb", finite_float, "NM", "hub Coulomb friction [N m]"),
    ("inductance", finite_float, "H", "motor inductance [H]"),
)
"""Dest, type, metavar and help of the simulated rig's numbers (default: HifiSpec's)."""
_QUANSER_SETTINGS: tuple[tuple[str, Any, str, str], ...] = (
    ("board", str, "TYPE", "HIL board type"),
    ("board_id", str, "ID", "board identifier"),
    ("encoder_channel", whole_number(), "CH", "encoder channel of the board"),
    ("gauge_channel", whole_number(), "CH", "gauge channel of the board"),
    ("motor_channel", whole_number(), "CH", "motor channel of the board"),
    ("amplifier_gain", finite_float, "G", "amplifier gain [V/V]"),
)
"""Dest, type, metavar and help of the Quanser rig's settings (default: QuanserRig's)."""


def _add_numbers(
    g: argparse.ArgumentParser | argparse._ArgumentGroup,
    rows: tuple[tuple[str, Any, float, str, str], ...],
) -> None:
    for flag, kind, default, metavar, what in rows:
        g.add_argument(flag, type=kind, default=default, metavar=metavar, help=what)


def _add_experiment_flags(e: argparse._ArgumentGroup) -> None:
    add_choice(
        e,
        "--experiment",
        EXPERIMENTS,
        "step: closed-loop step; pulse: open-loop voltage doublets with 0 V "
        "free-oscillation segments, for `cltune identify`",
    )
    _add_numbers(e, _PULSE_FLAGS)


def _add_safety_flags(s: argparse._ArgumentGroup) -> None:
    _add_numbers(s, _SAFETY_FLAGS)


def _add_sim_flags(g: argparse._ArgumentGroup) -> None:
    hifi = {f.name: f.default for f in dataclasses.fields(HifiSpec)}  # HifiSpec() loads the model
    g.add_argument("--real-time", action="store_true", default=None, help="pace by the wall clock")
    g.add_argument(
        "--sim-params",
        type=Path,
        default=None,
        metavar="FILE",
        help="parameters TOML of the simulated plant (default: the gains file's nominal)",
    )
    for dest, kind, metavar, what in _SIM_NUMBERS:
        shown = hifi[SIM_FIELDS[dest]]
        g.add_argument(
            _flag(dest), type=kind, default=None, metavar=metavar, help=f"{what} (default: {shown})"
        )
    add_seed(g, f"sensor noise seed (default: {hifi['seed']})")
    g.add_argument(
        "--ideal-sensors",
        action="store_true",
        default=None,
        help="exact angles: no encoder quantisation, gauge ADC or noise",
    )
    g.add_argument(
        "--output-delay-samples",
        type=int,
        default=None,
        choices=(0, 1),
        help="samples of delay between the command and the amplifier (default: the gains "
        "file's sampling.delay_samples, the loop it was validated on; another value needs "
        "--accept-unvalidated)",
    )
    g.add_argument(
        "--board-file",
        type=Path,
        default=None,
        metavar="FILE",
        help="keep the simulated amplifier's output in FILE, with the board's watchdog run "
        "by a separate process (shows that a killed run leaves 0 V; see docs/hardware.md)",
    )


def _add_quanser_flags(q: argparse._ArgumentGroup) -> None:
    defaults = inspect.signature(QuanserRig).parameters
    for dest, kind, metavar, what in _QUANSER_SETTINGS:
        shown = defaults[QUANSER_FIELDS[dest]].default
        q.add_argument(
            _flag(dest), type=kind, default=None, metavar=metavar, help=f"{what} (default: {shown})"
        )
    for what in ("encoder", "gauge"):
        shown = defaults[f"{what}_sign"].default
        q.add_argument(
            f"--{what}-sign",
            type=int,
            default=None,
            choices=(1, -1),
            help=f"sign of the {what} reading (default: {shown})",
        )


_LOOP_FLAGS = ("--rate", "--filter-hz", "--filter-damping")


def _loop_of(args: argparse.Namespace, loaded: LoadedGains) -> tuple[float, float, float]:
    """(rate [Hz], filter cut-off [Hz], damping) of the run: the flags given, else the gains
    file's loop (the one its validation was on)."""
    fmt = loaded.format
    stated = (fmt.rate_hz, fmt.filter_cutoff / (2.0 * math.pi), fmt.filter_damping)
    given = (args.rate, args.filter_hz, args.filter_damping)
    return tuple(s if g is None else g for s, g in zip(stated, given, strict=True))


def _refuse_another_loop(args: argparse.Namespace, loaded: LoadedGains, spec: RunSpec) -> None:
    """A validated file runs on the loop its validation was on: a rate, filter or output
    delay flag that asks for another one is refused unless --accept-unvalidated."""
    if args.accept_unvalidated or not loaded.format.validated:
        return
    fmt = loaded.format
    delay = args.output_delay_samples
    if delay is not None and delay != fmt.delay_samples:
        m = loaded.margins
        extra = (delay - fmt.delay_samples) * fmt.period
        if m is None:
            why = "the file records no delay margin"
        elif extra > m["delay_s"]:
            why = (
                f"{extra * 1e3:g} ms of extra delay is beyond the file's delay margin "
                f"{m['delay_s'] * 1e3:.3f} ms ({m['delay_s'] / fmt.period:.2f} samples): the "
                "loop is predicted to go unstable"
            )
        else:
            why = (
                f"the file's delay margin is {m['delay_s'] * 1e3:.3f} ms "
                f"({m['delay_s'] / fmt.period:.2f} samples), but the spec was not checked there"
            )
        raise ConfigError(
            f"--output-delay-samples: {delay} is not the gains file's sampling.delay_samples "
            f"{fmt.delay_samples}, the loop its validation was on ({why}); pass "
            "--accept-unvalidated to run it on another loop"
        )
    stated = (fmt.rate_hz, fmt.filter_cutoff, fmt.filter_damping)
    chosen = (spec.rate_hz, spec.filter_cutoff, spec.filter_damping)
    scale = (1.0, 2.0 * math.pi, 1.0)  # the flags' units: Hz, Hz, -
    for flag, want, got, unit in zip(_LOOP_FLAGS, stated, chosen, scale, strict=True):
        if not math.isclose(got, want, rel_tol=1e-12):
            raise ConfigError(
                f"{flag}: {got / unit:g} is not the gains file's {want / unit:g}, the loop its "
                "validation was on; pass --accept-unvalidated to run it on another loop"
            )


def _run_spec(args: argparse.Namespace, loaded: LoadedGains) -> RunSpec:
    rate, cutoff_hz, damping = _loop_of(args, loaded)
    return RunSpec(
        rate_hz=rate,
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
        filter_cutoff=2.0 * math.pi * cutoff_hz,
        filter_damping=damping,
    )


def _given(args: argparse.Namespace, fields: dict[str, str]) -> dict[str, Any]:
    """``{field: value}`` of the flags given, for ``fields`` (dest -> field)."""
    return {f: getattr(args, d) for d, f in fields.items() if getattr(args, d) is not None}


def _refuse_other_backend(args: argparse.Namespace) -> None:
    other = QUANSER_FIELDS if args.backend == "sim" else SIM_ONLY
    given = [_flag(dest) for dest in other if getattr(args, dest) is not None]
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
    changes: dict[str, Any] = {"rate_hz": spec.rate_hz, **_given(args, SIM_FIELDS)}
    if args.ideal_sensors:
        changes["sensors"] = SensorSpec.ideal()
    samples = args.output_delay_samples
    delay = (loaded.format.delay_samples if samples is None else samples) * spec.period
    return SimulatedRig(
        params,
        spec=HifiSpec(**changes),
        real_time=bool(args.real_time),
        output_delay_s=delay,
        board_file=args.board_file,
    )


def _quanser_rig(args: argparse.Namespace, loaded: LoadedGains) -> QuanserRig:
    return QuanserRig(L_link=loaded.params.L_link, **_given(args, QUANSER_FIELDS))


def _run_rig(args: argparse.Namespace) -> ExitCode:
    """run gains on a rig (simulated or Quanser) with safety limits and a log"""
    from tuner.control.gains_file import load_gains_file
    from tuner.hardware.runner import run_rig

    _refuse_other_backend(args)
    gains = gains_path(args, required=True)
    loaded = load_gains_file(gains, require_validation=not args.accept_unvalidated)
    spec = _run_spec(args, loaded)
    _refuse_another_loop(args, loaded, spec)
    if spec.experiment == "pulse" and spec.pulse_V > loaded.voltage_limit_V:
        raise ConfigError(
            f"--pulse-volts: must not exceed the gains file's voltage_limit_V "
            f"{loaded.voltage_limit_V:g} V, got {spec.pulse_V:g}"
        )
    out = out_folder(args.out, "rig")
    rig: Rig = _sim_rig(args, loaded, spec) if args.backend == "sim" else _quanser_rig(args, loaded)
    result = run_rig(
        rig,
        loaded,
        spec,
        out,
        progress=progress_lines(args),
        header_extra={"command": " ".join(["cltune", *sys.argv[1:]]) if sys.argv else ""},
    )
    code = ExitCode.RECORD_ELSEWHERE if result.record_elsewhere else RIG_EXIT[result.status]
    lost = result.record_elsewhere and not result.rescued_to
    print_result(
        result.summary(code),
        Path(result.rescued_to) if result.rescued_to else out,
        "log.csv (incomplete: the rest of the record is lost)" if lost else "",
    )
    if code != ExitCode.OK:
        quiet_print(f"cltune rig: {result.status}: {result.message}", file=sys.stderr)
    return code


# --------------------------------------------------------------------------- identify
def _add_identify(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "identify", _run_identify)
    p.add_argument("log", type=Path, help="log.csv written by `cltune rig`")
    add_out(p, "params.toml beside the log", metavar="FILE", what="parameters TOML to write")
    p.add_argument(
        "--params",
        type=Path,
        default=None,
        metavar="FILE",
        help="base parameters TOML for the fixed values (default: the log's nominal ones)",
    )
    add_choice(p, "--stiffness-from", ("lsq", "logdec"), "which K_st estimate to write")
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an existing --out file that identify did not write (default: refuse; a "
        "parameters TOML identify wrote is replaced; the log itself, a device or a link never)",
    )
    p.add_argument(
        "--accept-outliers",
        action="store_true",
        help="write estimates outside 1/3-3 x the base values (B_eq 1/5-5 x) anyway, with a "
        "warning; a sign or channel mistake or a fit at a bound is always refused (exit 8)",
    )


def _identify_wrote(path: Path) -> bool:
    """Whether ``path`` is a file identify writes: its report (``*.identify.json``, by name)
    or a parameters TOML (by its first line, :meth:`FlexibleLinkParams.to_toml`)."""
    if path.name.endswith(".identify.json"):
        return True
    try:
        with open(path, "rb") as fh:
            first = fh.readline(200)
    except OSError:
        return False
    return first.rstrip(b"\r\n") == PARAMS_TOML_HEADER.encode()


def _run_identify(args: argparse.Namespace) -> ExitCode:
    """identify K_st, link damping, motor constant and hub friction from a rig log

    Estimate the link stiffness and damping (CasADi least squares with the hub angle as
    input, and the free-oscillation log decrement of a pulse log) and the motor constant K_t
    = K_m and viscous friction B_eq (output-error fit of the hub) from a `cltune rig` log;
    write a parameters TOML for `cltune tune --params`. Refuses (exit 8, nothing written) a
    log with a sign or channel mistake, a fit that ends at a bound, or an estimate outside
    1/3-3 x the base values (B_eq 1/5-5 x); writes the file, warns and exits 9 when an
    estimate's 95 % confidence interval is wider than its tolerance (docs/hardware.md
    section 6).
    """
    from tuner.hardware.identify import IdentifyRefused, run_identify

    out = args.out if args.out is not None else args.log.parent / "params.toml"
    if out.exists() and out.is_dir() and not out.is_symlink():
        raise ConfigError(f"--out: {out} is a folder; give a file name such as params.toml")
    for path in (out, out.with_name(out.stem + ".identify.json")):
        check_out_file(path, force=args.force, ours=_identify_wrote, inputs=(args.log,))
    try:
        check_out_dir(out.parent)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("--out: ", "--out: folder ", 1)) from None
    try:
        result, toml_path, json_path = run_identify(
            args.log,
            out,
            params_file=args.params,
            stiffness_source=args.stiffness_from,
            accept_outliers=args.accept_outliers,
        )
    except IdentifyRefused as exc:
        for line in exc.lines():
            quiet_print(f"cltune identify: {line}", file=sys.stderr)
        return ExitCode.IDENTIFY_REFUSED
    quiet_print(result.report())
    print_wrote(toml_path, f" and {json_path}")
    if result.uncertain:
        for line in result.uncertain:
            quiet_print(f"cltune identify: warning: {line}", file=sys.stderr)
        return ExitCode.IDENTIFY_UNCERTAIN
    quiet_print(f"next: cltune tune --params {toml_path}")
    return ExitCode.OK
