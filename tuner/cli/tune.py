"""``cltune tune``: tune the CL gains robustly (the main job).

The flags overlay the study config (``--config``, else the embedded default study); errors in
the config name its fields (``tune.scenarios: ...``). Exit 0 with gains.json, 4
(:attr:`ExitCode.NO_GAINS_SHIPPED`) when no gains meet the spec or pass the check on the loop
that runs: then the run's files are ``failed-report.md``, ``failed-metrics.json`` (and
``failed-*.png``), and an earlier result in the folder stays untouched.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from plant.errors import ConfigError
from plant.parameters import ACTUATOR_LIMIT_V
from tuner.cli._common import (
    ExitCode,
    add_command,
    add_out,
    add_seed,
    add_whole,
    finite_float,
    out_folder,
    print_result,
    quiet_print,
    reporter,
)
from tuner.tuning.defaults import default_config_document

__all__ = ["add_commands"]

RENAMED: dict[str, str | None] = {"objective": None}
"""A bare ``objective`` in a message is the config's [objective] table, not ``--objective``."""


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``tune`` to the ``cltune`` subcommands (the flags' defaults shown are the
    embedded default study's)."""
    default = default_config_document()
    p = add_command(
        sub,
        "tune",
        _run_tune,
        renamed=RENAMED,
        help="tune the CL gains robustly (the main job; no arguments = embedded default study)",
        description="Tune the CL gains over sampled plant scenarios on the loop that runs "
        "and write gains.json, metrics.json, report.md and figures (exit 4, no gains: "
        "failed-report.md, failed-metrics.json, failed-*.png; an earlier result stays "
        "untouched). Default objective: the "
        "shortest worst-case settling time that meets the [spec] table (overshoot, peak "
        f"deflection, both step sizes, the {ACTUATOR_LIMIT_V:g} V clamp).",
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
    add_out(p, "runs/tune-<time>")
    _add_search_flags(
        p.add_argument_group("search (default: the config's [tune] and [loop] tables)"), default
    )
    _add_spec_flags(
        p.add_argument_group("specification (default: the config's [spec] table)"),
        default["spec"],
    )


MODE_HELP = (
    "which CL gains the optimiser frees: 'all' (a2, a3, epsilon and c0; a1 stays the "
    "start's) or 'epsilon,c0' (only those two; a1, a2, a3 stay the start's), or both as a "
    "comma list ('epsilon,c0,all'). The weighted objective tunes only the modes given "
    "(without --mode: both, epsilon,c0 first as a warm start of all) and the first one "
    "given ships if it passes the check on the loop that runs, else the other; the spec "
    "objective tunes one mode"
)
"""Help of ``tune --mode``."""


def parse_modes(text: str) -> list[str]:
    """The modes of ``--mode``: one of :data:`~tuner.tuning.config.MODES` or a comma list of
    them (``epsilon,c0`` is one mode: its comma is part of its name), in the order given.

    Raises
    ------
    argparse.ArgumentTypeError
        An unknown name, a name given twice, or nothing (the message lists the valid ones).
    """
    from tuner.tuning.config import MODES

    words, modes = [w.strip() for w in text.split(",")], []
    i = 0
    while i < len(words):
        pair = ",".join(words[i : i + 2])
        name = pair if pair in MODES else words[i]
        if name not in MODES or name in modes:
            why = "given twice" if name in modes else "unknown mode"
            raise argparse.ArgumentTypeError(
                f"{why} {name!r} in {text!r}; valid: {' or '.join(sorted(MODES, reverse=True))}"
                ", or both as a comma list (epsilon,c0,all)"
            )
        modes.append(name)
        i += name.count(",") + 1
    return modes


_CHOICES: tuple[tuple[str, str, tuple[str, ...], str], ...] = (
    (
        "objective",
        "tune",
        ("spec", "weighted"),
        "spec (fastest settling meeting the specification, on the sampled loop) or weighted "
        "(the [objective] surrogates on the design model: implies --model design, and is "
        "implied by it)",
    ),
    (
        "aggregate",
        "tune",
        ("mean", "worst", "cvar"),
        "how the objective combines the scenarios: worst (the largest over the scenarios), "
        "cvar (the mean over the worst 1 - tune.cvar_beta share of them: with the default "
        "cvar_beta {cvar_beta:g}, the worst {worst_pct:g} %%) or mean (the average; weighted "
        "objective only)",
    ),
    (
        "model",
        "loop",
        ("sampled", "design"),
        "model the optimiser tunes on: sampled (the 3-mode loop that runs on the rig; the "
        "spec objective) or design (the paper's continuous one-mode model; the weighted "
        "objective); gains ship only if they pass the sampled-loop check either way",
    ),
)
"""Flag (dest), its config table, its choices and help (``{cvar_beta}``, ``{worst_pct}``:
the default study's)."""
_LIMITS: tuple[tuple[str, str, Any, str, str], ...] = (
    ("overshoot_max", "overshoot_pct_max", finite_float, "PCT", "largest overshoot [%%]"),
    (
        "peak_alpha_max",
        "peak_alpha_deg_max",
        finite_float,
        "DEG",
        "largest tip deflection, gauge and true [deg]",
    ),
    (
        "settling_max",
        "settling_s_max",
        float,  # inf is allowed
        "S",
        "upper limit on the settling time [s]; inf: none, only minimised",
    ),
    (
        "disk_margin_min",
        "disk_margin_min",
        finite_float,
        "ALPHA",
        "least balanced disk margin of the loop broken at the plant input, every plant "
        "checked, both readings, in [0, 2) (0.3: +-2.6 dB with +-17 deg; 0: no limit)",
    ),
    (
        "delay_margin_min",
        "delay_margin_s_min",
        finite_float,
        "S",
        "least exact delay margin [s] (extra input delay the loop stands; 0.001 is one period "
        "at 1 kHz; 0: no limit)",
    ),
)
"""Flag (dest), its [spec] key, type, metavar and help."""


def _add_search_flags(g: argparse._ArgumentGroup, default: dict[str, Any]) -> None:
    g.add_argument(
        "--mode",
        type=parse_modes,
        default=None,
        metavar="MODE[,MODE]",
        help=f"{MODE_HELP} (default: {default['tune']['mode']}; the weighted objective tunes "
        "both then)",
    )
    beta = default["tune"]["cvar_beta"]
    for dest, table, choices, what in _CHOICES:
        g.add_argument(
            "--" + dest,
            choices=choices,
            default=None,
            help=what.format(cvar_beta=beta, worst_pct=round(100 * (1 - beta), 6))
            + f" (default: {default[table][dest]})",
        )
    add_whole(
        g,
        "--scenarios",
        "plant scenarios the optimiser tunes on: N samples of the uncertainty box "
        "(the config's [uncertainty] table; more: more robust, slower; a fresh hold-out "
        f"set and the box corners check the result) (default: {default['tune']['scenarios']})",
        minimum=1,
    )
    add_seed(
        g,
        "seed of the tuning scenarios (a whole number >= 0, as tune.seed; the same seed "
        "gives the same scenarios, the hold-out set has its own) "
        f"(default: {default['tune']['seed']})",
    )


def _add_spec_flags(g: argparse._ArgumentGroup, default: dict[str, Any]) -> None:
    for dest, key, kind, metavar, what in _LIMITS:
        g.add_argument(
            "--" + dest.replace("_", "-"),
            type=kind,
            default=None,
            metavar=metavar,
            help=f"{what} (default: {default[key]:g})",
        )
    g.add_argument(
        "--steps",
        type=str,
        default=None,
        metavar="DEG[,DEG...]",
        help="step sizes the gains must serve [deg] "
        f"(default: {','.join(f'{v:g}' for v in default['steps_deg'])})",
    )


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The config tables the flags set."""
    tune = {
        k: getattr(args, k)
        for k in ("aggregate", "scenarios", "seed")
        if getattr(args, k) is not None
    }
    if args.mode:  # the first mode given is the one preferred at the gate
        tune["mode"] = args.mode[0]
    # one tuning path per model: each of the two flags implies the other's pairing
    objective = args.objective or ("weighted" if args.model == "design" else None)
    if objective:
        tune["objective"] = objective
    model = args.model or ("design" if args.objective == "weighted" else None)
    overrides: dict[str, Any] = {"tune": tune}
    if model:
        overrides["loop"] = {"model": model}
    spec = _spec_overrides(args)
    if spec:
        overrides["spec"] = spec
    return overrides


def _spec_overrides(args: argparse.Namespace) -> dict[str, Any]:
    spec = {
        key: getattr(args, dest) for dest, key, *_ in _LIMITS if getattr(args, dest) is not None
    }
    if args.steps is not None:
        try:
            spec["steps_deg"] = [float(v) for v in args.steps.split(",")]
        except ValueError:
            raise ConfigError(
                f"--steps: expected step sizes in deg separated by commas, got {args.steps!r}"
            ) from None
    return spec


def _run_tune(args: argparse.Namespace) -> ExitCode:
    from tuner.tuning.config import load_tune_config
    from tuner.tuning.job import run_tune_job

    cfg = load_tune_config(args.config, overrides=_overrides(args), params_file=args.params)
    out = out_folder(args.out, "tune")
    outcome = run_tune_job(cfg, out, progress=reporter(args), modes=args.mode)
    quiet_print(f"model: {_model_line(cfg)}")
    print_result(outcome.summary, out, "" if outcome.gains_written else " (gains.json not written)")
    return ExitCode.OK if outcome.shipped else ExitCode.NO_GAINS_SHIPPED


def _model_line(cfg: Any) -> str:
    """Which model the tune optimised on and which one decided whether the gains ship."""
    if cfg.loop_model == "sampled":
        return f"tuned and checked on the {cfg.loop.label}"
    from tuner.sim.closed_loop import DESIGN_MODEL_LABEL

    return f"tuned on the {DESIGN_MODEL_LABEL}; checked on the {cfg.loop.label}"
