"""The analysis commands of ``cltune``: ``certify``, ``validate``, ``robustness``, ``pareto``,
``margins``.

Errors follow the CLI's rule: one line naming the flag or field and the rule, exit code 2;
``certify`` (and ``robustness``) exit 3 when the gains are not certified, ``validate``
exits 10 when the validation fails (:class:`~tuner.cli._common.ExitCode`). These commands
examine gains, so they read gains files whether or not the file records a passed validation
(``require_validation=False``). The library modules are imported by the handlers; the
parsers take their defaults from :mod:`tuner.analysis.defaults`, so that ``--help`` loads
neither cvxpy nor CasADi.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

from plant.errors import ConfigError
from tuner.analysis import defaults
from tuner.cli._common import (
    ExitCode,
    add_choice,
    add_command,
    add_gains,
    add_out,
    add_samples,
    add_seed,
    add_whole,
    finite_float,
    make_out_dir,
    out_folder,
    print_result,
    probability,
    quiet_print,
    reporter,
)

if TYPE_CHECKING:
    from tuner.analysis.certificate import CertificateOptions, SampledCertificateOptions
    from tuner.control.gains_file import LoadedGains
    from tuner.tuning.specification import Specification

__all__ = ["add_commands"]


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``certify``, ``validate``, ``robustness``, ``pareto`` and ``margins`` to ``cltune``."""
    _add_certify(sub)
    _add_validate(sub)
    _add_robustness(sub)
    _add_pareto(sub)
    _add_margins(sub)


def _add_config_and_out(p: argparse.ArgumentParser, command: str) -> None:
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="TOML with tune-config tables ([uncertainty], [experiment], ...; see "
        "tuner/tuning/default_study.toml) and analysis tables (default: the embedded study)",
    )
    add_out(p, f"runs/{command}-<time>")


def _add_parallel(
    p: argparse.ArgumentParser, default: str = "one per core; 1 = in this process"
) -> None:
    g = p.add_argument_group("parallel simulation")
    add_whole(
        g,
        "--workers",
        f"local worker processes (default: {default})",
        minimum=1,
        metavar="W",
    )
    g.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run the simulations on a Dask distributed cluster (e.g. tcp://host:8786); "
        "needs dask[distributed]; same results as the local pool",
    )


def _certified(cert: Any) -> ExitCode:
    """0 when the certificate certifies, else :attr:`ExitCode.NOT_CERTIFIED`."""
    return ExitCode.OK if cert.certified else ExitCode.NOT_CERTIFIED


def _gains_inputs(args: argparse.Namespace) -> tuple[LoadedGains, Any, Any, Path]:
    """The gains file (read whether or not it records a passed validation), the analysis
    config of ``--config``, its box around the file's nominal plant, and the checked output
    folder of the command."""
    from tuner.analysis.study_kinds import analysis_config, box_for
    from tuner.control.gains_file import load_gains_file

    loaded = load_gains_file(args.gains, require_validation=False)
    cfg = analysis_config(args.config)
    return loaded, cfg, box_for(cfg, loaded), out_folder(args.out, args.command)


# --------------------------------------------------------------------------- certify
def _add_certify(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "certify",
        _run_certify,
        renamed={
            "certificate.samples": "--samples",
            "certificate.validation_samples": "--validation-samples",
        },
    )
    add_gains(p)
    add_choice(
        p,
        "--model",
        defaults.CERTIFY_MODELS,
        "sampled: the sampled N-mode loop; design: the continuous design model",
    )
    g = p.add_argument_group("certificate")
    add_samples(
        g,
        "Sobol scenarios in addition to the box vertices "
        f"(default: {defaults.CERTIFICATE_SAMPLES})",
        default=None,
        minimum=0,
    )
    add_seed(g, f"seed of those samples (default: {defaults.CERTIFICATE_SEED})")
    g.add_argument("--no-vertices", action="store_true", help="leave out the 2^d vertices")
    solvers = defaults.SDP_SOLVERS
    add_choice(
        g,
        "--solver",
        solvers,
        f"SDP solver (default: [certificate] solver, else {solvers[0]})",
        default=None,
    )
    add_whole(
        g,
        "--validation-samples",
        "fresh iid box plants checked against the certificate afterwards "
        f"(default: {defaults.CERTIFICATE_VALIDATION_SAMPLES})",
        minimum=0,
        metavar="M",
    )
    g.add_argument(
        "--roa-decay",
        type=finite_float,
        default=None,
        metavar="R",
        help="--model design: decay rate the invariant ellipsoid must guarantee [1/s] "
        f"(default: {defaults.ROA_DECAY:g})",
    )
    _add_config_and_out(p, "certify")


def _cert_options(args: argparse.Namespace) -> CertificateOptions | SampledCertificateOptions:
    """The options of the model ``args.model`` certifies: the ``[certificate]`` table of
    ``--config`` (its keys those of the model's options), the flags on top (``--roa-decay``:
    design only)."""
    from tuner.analysis.certificate import CertificateOptions, SampledCertificateOptions
    from tuner.analysis.study_kinds import certificate_options, read_tables

    kw: dict[str, Any] = {}
    if args.solver is not None:
        kw["solver"] = args.solver
    if args.no_vertices:
        kw["vertices"] = False
    for key in ("samples", "seed", "validation_samples"):
        if getattr(args, key) is not None:
            kw[key] = getattr(args, key)
    if args.model == "sampled" and args.roa_decay is not None:
        raise ConfigError(
            "--roa-decay: only with --model design (the sampled-loop certificate has no "
            "region-of-attraction part)"
        )
    if args.roa_decay is not None:
        kw["roa_decay"] = args.roa_decay
    cls = SampledCertificateOptions if args.model == "sampled" else CertificateOptions
    table = {**read_tables(args.config).get("certificate", {}), **kw}
    if not table.get("vertices", True) and table.get("samples", cls().samples) == 0:
        raise ConfigError("--no-vertices: needs --samples >= 1 (no scenarios otherwise)")
    return certificate_options(table, options=cls)


def _run_certify(args: argparse.Namespace) -> ExitCode:
    """certify robust stability of a gains file (LMIs) on the sampled loop or the design model

    Default (--model sampled): the sampled N-mode loop that runs on the rig ([loop] table of
    --config: modes, rate, filters, gauge), for alpha read from the strain gauge and from
    the tip angle: eigenvalues of every box vertex (all dimensions, modal damping and gauge
    gain included) and Sobol sample, then a discrete-time common quadratic Lyapunov function
    (best decay rate by bisection, cutting planes, every answer verified in numpy). --model
    design: the continuous design model's certificate (Lyapunov LMIs, eq. 45 Hessian, region
    of attraction). Exit 0 when certified, 3 when not, 2 on errors.
    """
    from tuner.analysis.certificate import (
        SampledCertificateOptions,
        certify_sampled,
        write_sampled_certificate,
    )
    from tuner.analysis.study_kinds import certify_gains, write_certificate

    opts = _cert_options(args)
    loaded, cfg, box, out = _gains_inputs(args)
    if isinstance(opts, SampledCertificateOptions):
        cert = certify_sampled(
            loaded.K,
            box,
            loop=cfg.loop,
            options=opts,
            nominal=loaded.params,
            progress=reporter(args),
        )
        write = write_sampled_certificate
    else:
        cert = certify_gains(loaded, cfg, box, opts, progress=reporter(args))
        write = write_certificate
    make_out_dir(out)
    write(cert, out)
    print_result(cert.markdown(), out)
    return _certified(cert)


# --------------------------------------------------------------------------- validate
FIDELITIES = ("sampled", "design", "high")
"""The loops ``validate --fidelity`` runs the gains on (default: the sampled loop)."""


def _add_validate(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "validate",
        _run_validate,
        help="Monte Carlo validation of a gains file on fresh plant samples against its spec "
        "(yield, bound; PASS/FAIL)",
        description="Simulate the gains (and --compare controllers) on N fresh iid plants of "
        "the uncertainty box and judge every plant by the specification recorded in the gains "
        "file (validation.spec, written by the spec tune), else by the [spec] table of "
        "--config or the default study; report the yield, the Clopper-Pearson bound on the "
        "violation probability and PASS (every plant meets the spec) or FAIL (exit "
        f"{int(ExitCode.VALIDATION_FAILED)}). N, the seed and the confidence default to the "
        "[montecarlo] table of --config (or the default study).",
    )
    add_gains(p)
    add_samples(
        p,
        f"fresh iid box plants (default: [montecarlo] samples, {defaults.MONTE_CARLO_SAMPLES} "
        "in the default study: "
        "enough that 0 violations bound the violation probability by 0.5%% at 99%% "
        f"confidence; --fidelity high: {defaults.HIFI_DEFAULT_SAMPLES}, the same rule for 1%%)",
        default=None,
        minimum=1,
    )
    add_seed(p, "sampling seed (default: [montecarlo] seed)")
    _add_limit_flags(p.add_argument_group("specification (on top of the gains file's)"))
    p.add_argument(
        "--compare",
        nargs="+",
        default=[],
        metavar="G",
        help="other gains files or built-ins paper, pfl, lqr, on the same plants "
        "(--fidelity sampled and design)",
    )
    p.add_argument(
        "--fidelity",
        choices=FIDELITIES,
        default="sampled",
        help="sampled: the sampled multi-mode loop of the [loop] table, at every step "
        "of the spec, as the tune's hold-out; design: the continuous design model (the "
        "experiment's step); high: the higher-fidelity loop "
        "(tuner.analysis.high_fidelity: quantised sensors and noise, the nominal plant too, "
        "a case also fails when unstable); every loop in chunks of plants over --workers or "
        "--scheduler, the same result for any of them",
    )
    _add_parallel(
        p,
        "in this process for the sampled loop, whose C kernel runs on every core, and for "
        f"a high-fidelity run of at most {defaults.VALIDATE_POOL_MIN_HIFI_CASES} cases; else "
        "one per core",
    )
    _add_config_and_out(p, "validate")


def _add_limit_flags(g: argparse._ArgumentGroup) -> None:
    g.add_argument(
        "--spec-settling",
        type=finite_float,
        default=None,
        metavar="S",
        help="settling-time limit [s] (spec field settling_s_max)",
    )
    g.add_argument(
        "--spec-alpha-deg",
        type=finite_float,
        default=None,
        metavar="D",
        help="peak tip-deflection limit [deg] (spec field peak_alpha_deg_max)",
    )
    g.add_argument(
        "--spec",
        action="append",
        default=None,
        metavar="FIELD=VALUE",
        help="another field of the specification, e.g. overshoot_pct_max=10 (repeatable; "
        "the fields of the [spec] table)",
    )
    g.add_argument(
        "--confidence",
        type=probability,
        default=None,
        metavar="C",
        help="confidence of the bound on the violation probability (default: [montecarlo] "
        "confidence)",
    )


def _given_limits(args: argparse.Namespace) -> dict[str, float]:
    """The specification fields the flags give (``--spec-settling``, ``--spec-alpha-deg``,
    ``--spec FIELD=VALUE``)."""
    limits: dict[str, float] = {}
    if args.spec_settling is not None:
        limits["settling_s_max"] = args.spec_settling
    if args.spec_alpha_deg is not None:
        limits["peak_alpha_deg_max"] = args.spec_alpha_deg
    for item in args.spec or []:
        name, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--spec: expected FIELD=VALUE, got {item!r}")
        try:
            limits[name.strip()] = float(value)
        except ValueError:
            raise ConfigError(f"--spec: {name.strip()}: expected a number, got {value!r}") from None
    return limits


def _validation_spec(
    args: argparse.Namespace, loaded: LoadedGains, cfg: Any
) -> tuple[Specification, str]:
    """The specification ``validate`` judges by and where it comes from: the gains file's
    ``validation.spec``, else the config's (or the default study's) ``[spec]``; the flags'
    fields on top."""
    from tuner.tuning.specification import Specification

    recorded = (loaded.validation or {}).get("spec")
    if recorded is not None:
        spec = Specification.from_dict(recorded, f"{args.gains}: validation.spec")
        source = "the gains file's spec (validation.spec)"
    else:
        spec = cfg.specification
        source = (
            f"the [spec] of {args.config}"
            if args.config is not None
            else "the default study's [spec]"
        ) + " (the gains file records no spec)"
    given = _given_limits(args)
    known = [f.name for f in dataclasses.fields(Specification)]
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise ConfigError(
            f"--spec: unknown field(s) {', '.join(unknown)}; known: {', '.join(known)}"
        )
    if given:
        try:
            spec = dataclasses.replace(spec, **given)
        except ConfigError as exc:
            raise ConfigError(f"--spec: {exc}") from None
        source += ", with " + ", ".join(f"{k} = {v:g}" for k, v in given.items())
    return spec, source


def _run_validate(args: argparse.Namespace) -> ExitCode:
    from tuner.analysis.montecarlo import run_monte_carlo, summary_markdown, write_monte_carlo
    from tuner.analysis.study_kinds import candidates_for, with_margins
    from tuner.sim.parallel import make_executor
    from tuner.tuning.config import montecarlo_settings

    if args.fidelity == "high" and args.compare:
        raise ConfigError("--compare: only with --fidelity sampled or design")
    loaded, cfg, box, out = _gains_inputs(args)
    mc_table = montecarlo_settings(cfg.document["montecarlo"])
    if args.fidelity == "high" and args.samples is None:
        args.samples = defaults.HIFI_DEFAULT_SAMPLES
    for key in ("samples", "seed", "confidence"):
        if getattr(args, key) is None:
            setattr(args, key, mc_table[key])
    if args.workers is None and args.scheduler is None:
        args.workers = defaults.validate_workers(args.fidelity, args.samples)
    spec, source = _validation_spec(args, loaded, cfg)
    if args.fidelity == "high":
        return _run_validate_high(args, loaded, cfg, box, out, spec)
    stem = Path(args.gains).stem
    candidates = candidates_for(
        loaded, args.compare, cfg, name="tuned" if stem == "gains" else stem
    )
    with make_executor(args.workers, args.scheduler) as ex:
        res = run_monte_carlo(
            candidates,
            box,
            specification=spec,
            spec_source=source,
            loop=cfg.loop if args.fidelity == "sampled" else None,
            samples=args.samples,
            seed=args.seed,
            confidence=args.confidence,
            executor=ex,
            progress=reporter(args),
        )
    res = with_margins(res, loaded, cfg)
    make_out_dir(out)
    write_monte_carlo(res, out)
    print_result(summary_markdown(res), out)
    return ExitCode.OK if res.passed else ExitCode.VALIDATION_FAILED


def _run_validate_high(
    args: argparse.Namespace,
    loaded: LoadedGains,
    cfg: Any,
    box: Any,
    out: Path,
    limits: Specification,
) -> ExitCode:
    """``validate --fidelity high``: the high-fidelity loop of the config's [loop] table
    with the rig's sensors (tuner.analysis.high_fidelity); exit 10 on a fail."""
    from plant.sensors import SensorSpec
    from tuner.analysis.high_fidelity import require_hifi_memory, validate_high_fidelity
    from tuner.analysis.margin_study import margin_summary, require_margin_memory
    from tuner.analysis.study_kinds import spec_for
    from tuner.sim.parallel import make_executor
    from tuner.sim.sampled_loop import nominal_scenario
    from tuner.sim.validation_cases import iid_unit_samples

    spec = spec_for(cfg, loaded.voltage_limit_V)
    require_hifi_memory(args.samples, spec)  # before the margins' samples are drawn
    require_margin_memory(args.samples, 0)
    hifi = cfg.loop.hifi_spec(nominal_scenario(loaded.params), sensors=SensorSpec())
    # the margins on the loop that runs, over the same plants as the cases
    sets = {"nominal": [nominal_scenario(loaded.params)]}
    if args.samples:
        sets["samples"] = box.scenarios_at_unit(
            iid_unit_samples(box.dimension, args.samples, args.seed)
        )
    # out (checked by out_folder) is created by validate_high_fidelity once its arguments,
    # memory estimate included, are accepted: a refusal leaves no folder
    margins = margin_summary(loaded.K, cfg, sets)
    with make_executor(args.workers, args.scheduler) as ex:
        result = validate_high_fidelity(
            loaded,
            box=box,
            samples=args.samples,
            seed=args.seed,
            spec=spec,
            out=out,
            progress=reporter(args),
            hifi=hifi,
            limits=limits,
            confidence=args.confidence,
            margins=margins,
            executor=ex,
        )
    print_result(result["markdown"], out)
    return ExitCode.OK if result["verdict"]["passed"] else ExitCode.VALIDATION_FAILED


# --------------------------------------------------------------------------- pareto
def _add_pareto(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "pareto", _run_pareto, renamed={"objective": None})
    add_choice(
        p,
        "--objective",
        ("spec", "weighted"),
        "spec (default) or weighted (the surrogate sweep)",
        default=None,
    )
    p.add_argument(
        "--alpha-limits",
        type=str,
        default=None,
        metavar="DEG[,DEG...]",
        help="spec sweep: deflection limits [deg] "
        f"(default: {','.join(f'{a:g}' for a in defaults.PARETO_ALPHA_LIMITS)})",
    )
    w = p.add_argument_group("weighted sweep (default: the config's [pareto] table)")
    add_choice(
        w,
        "--mode",
        ("epsilon,c0", "all", "both"),
        "which gains are free (default: both)",
        default=None,
    )
    for flag, lo, metavar, what, shown in (
        ("--points", 2, "N", "points per front", defaults.PARETO_POINTS),
        ("--grid", 0, "G", "heat-map cells per axis; 0: no heat maps", defaults.PARETO_GRID),
    ):
        add_whole(w, flag, f"{what} (default: {shown})", minimum=lo, metavar=metavar)
    w.add_argument(
        "--cold", action="store_true", help="no warm starts (every point from the start gains)"
    )
    _add_parallel(p)
    _add_config_and_out(p, "pareto")


def _pareto_table(args: argparse.Namespace) -> dict[str, Any]:
    """The config's [pareto] table with the flags applied."""
    from tuner.analysis.study_kinds import read_tables

    if args.grid == 1:
        raise ConfigError("--grid: expected 0 (no heat maps) or a whole number >= 2, got 1")
    table = dict(read_tables(args.config).get("pareto", {}))
    if args.mode is not None:
        table["modes"] = ["epsilon,c0", "all"] if args.mode == "both" else [args.mode]
    if args.points is not None:
        table["points"] = args.points
    if args.grid is not None:
        table["grid"] = args.grid
    if args.cold:
        table["warm"] = False
    return table


def _run_pareto(args: argparse.Namespace) -> ExitCode:
    """Pareto front of specifications: minimum worst-case settling time against the deflection
    limit

    Spec objective (default): sweeps spec.peak_alpha_deg_max (--alpha-limits, default 12 to
    2 deg), solving the spec problem at each limit warm-started from its neighbour, checks
    each point on a hold-out set and the high-fidelity loop, and plots the front with the
    paper, PFL and LQR; writes pareto.json, pareto.md, pareto.png. With --objective
    weighted: the epsilon-constraint sweep of the weighted surrogates (a [pareto] table in
    --config sets its details; writes heatmaps.png too).
    """
    from tuner.analysis.pareto import run_pareto
    from tuner.analysis.study_kinds import (
        analysis_config,
        pareto_config_from_mapping,
        pareto_markdown,
    )
    from tuner.sim.closed_loop import DESIGN_MODEL_LABEL
    from tuner.sim.parallel import make_executor

    cfg = analysis_config(args.config)
    pcfg = pareto_config_from_mapping(_pareto_table(args), peak_p=cfg.weights.peak_p)
    if (args.objective or cfg.objective) == "spec":
        return _run_spec_pareto(args, cfg)
    out = out_folder(args.out, "pareto")
    with make_executor(args.workers, args.scheduler) as ex:
        doc = run_pareto(cfg, pcfg, out, executor=ex, progress=reporter(args))
    quiet_print(
        f"model: {DESIGN_MODEL_LABEL} (surrogates and exact metrics); the stability of "
        f"every front point checked on the {cfg.loop.label}"
    )
    print_result(pareto_markdown(doc), out)
    return ExitCode.OK


def _run_spec_pareto(args: argparse.Namespace, cfg: Any) -> ExitCode:
    from tuner.analysis.spec_pareto import run_spec_pareto, spec_pareto_markdown

    limits = defaults.PARETO_ALPHA_LIMITS
    if args.alpha_limits is not None:
        try:
            limits = tuple(float(v) for v in args.alpha_limits.split(","))
        except ValueError:
            raise ConfigError(
                f"--alpha-limits: expected limits in deg separated by commas, got "
                f"{args.alpha_limits!r}"
            ) from None
    if cfg.loop_model != "sampled":
        raise ConfigError("pareto: the spec sweep runs on the sampled loop (loop.model = sampled)")
    out = out_folder(args.out, "pareto")
    doc = run_spec_pareto(cfg, out, alpha_limits=limits, progress=reporter(args))
    print_result(spec_pareto_markdown(doc), out)
    return ExitCode.OK


# --------------------------------------------------------------------------- robustness
def _add_robustness(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "robustness", _run_robustness)
    add_gains(p)
    add_samples(p, "Monte Carlo plants", default=defaults.MONTE_CARLO_SAMPLES, minimum=1)
    add_seed(p, "Monte Carlo seed", default=defaults.MONTE_CARLO_SEED)
    _add_parallel(p)
    _add_config_and_out(p, "robustness")


def _run_robustness(args: argparse.Namespace) -> ExitCode:
    """design-model certificate + Monte Carlo of a gains file against the paper, PFL and LQR

    Runs certify --model design on the gains file and on the paper's gains, then validate
    with --compare paper pfl lqr (design model); writes every file of both and summary.md.
    Exit 0 when the gains file is certified on the design model, 3 when not. For the loop
    that runs, use certify and validate --fidelity high.
    """
    from plant._io import atomic_write_text
    from tuner.analysis.study_kinds import (
        analysis_config,
        certificate_options,
        read_tables,
        run_robustness,
    )
    from tuner.control.gains_file import load_gains_file
    from tuner.sim.parallel import make_executor

    loaded = load_gains_file(args.gains, require_validation=False)
    cfg = analysis_config(args.config)
    opts = certificate_options(read_tables(args.config).get("certificate", {}))
    out = out_folder(args.out, "robustness")
    make_out_dir(out)
    with make_executor(args.workers, args.scheduler) as ex:
        cert, _, text = run_robustness(
            loaded,
            cfg,
            out,
            cert_options=opts,
            samples=args.samples,
            seed=args.seed,
            executor=ex,
            progress=reporter(args),
        )
    atomic_write_text(out / "summary.md", "# cltune robustness\n\n" + text)
    print_result(text, out)
    return _certified(cert)


# --------------------------------------------------------------------------- margins
def _add_margins(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "margins", _run_margins)
    add_gains(p)
    g = p.add_argument_group("scenarios")
    add_samples(
        g,
        "fresh box samples (default: the config's holdout_samples, 256); 0: corners only",
        default=None,
        minimum=0,
    )
    add_seed(g, "seed of those samples (default: the config's holdout_seed)")
    g.add_argument("--no-corners", action="store_true", help="leave out the 2^d box corners")
    g.add_argument(
        "--no-search", action="store_true", help="skip the local worst-case search over the box"
    )
    _add_config_and_out(p, "margins")


def _run_margins(args: argparse.Namespace) -> ExitCode:
    """stability margins of a gains file on the sampled loop, broken at the plant input

    The loop that runs ([loop] table of --config), broken at the applied voltage,
    unsaturated, closed loop 1/(1 + L), for alpha read from the strain gauge and from the
    tip angle: the balanced disk margin (with the gain and phase it guarantees), the modulus
    margin min |1 + L|, the lower and upper gain margins, the phase margin and the exact
    delay margin of every scenario of the hold-out set the tune uses (--samples, --seed) and
    of the box corners, the worst of each with its plant, and a local search over the box
    from the worst samples (docs/margins.md). Writes margins.json, margins.md and two
    figures. Exit 0 when computed, 2 on errors.
    """
    from tuner.analysis.margin_study import margin_study, require_margin_memory, write_margins

    loaded, cfg, box, out = _gains_inputs(args)
    n = cfg.holdout_samples if args.samples is None else args.samples
    seed = cfg.holdout_seed if args.seed is None else args.seed
    if n == 0 and args.no_corners:
        raise ConfigError("--no-corners: needs --samples >= 1 (no scenarios otherwise)")
    require_margin_memory(n, 0 if args.no_corners else 2**box.dimension)
    sets = {
        "holdout": box.sample_scenarios(n, seed=seed, method=cfg.sampler) if n else [],
        "corners": [] if args.no_corners else box.vertex_scenarios(),
    }
    study = margin_study(
        loaded.K, cfg.loop, sets, box, search=not args.no_search, progress=reporter(args)
    )
    make_out_dir(out)
    write_margins(study, out)
    print_result(study.markdown() + "\n\n" + "\n".join(study.verdicts()), out)
    return ExitCode.OK
