"""The analysis commands of ``cltune``: ``certify``, ``validate``, ``robustness``, ``pareto``.

Registered by :func:`add_commands` (picked up by :mod:`tuner.cli`). Errors follow the CLI's
rule: one line naming the flag or field and the rule, exit code 2; ``certify`` (and
``robustness``) exit 3 when the gains are not certified, ``validate --fidelity high`` exits 3
when the validation fails. These commands examine gains, so they read gains files whether
or not the file records a passed validation (``require_validation=False``).
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import sys
from pathlib import Path
from typing import Any

from plant.errors import ConfigError
from tuner.analysis.certificate import (
    EXIT_NOT_CERTIFIED,
    MODELS,
    SOLVERS,
    CertificateOptions,
    SampledCertificateOptions,
    certify,
    certify_sampled,
    write_sampled_certificate,
)
from tuner.analysis.montecarlo import DEFAULT_LIMITS, YieldSpec, run_monte_carlo, summary_markdown
from tuner.analysis.montecarlo import write_monte_carlo as _write_mc
from tuner.cli import _check_out_dir, _make_out_dir, default_out_dir
from tuner.control.gains_file import load_gains_file
from tuner.sim.parallel import make_executor

__all__ = ["add_commands"]


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _add_common(p: argparse.ArgumentParser, *, config: bool = True, out: str = "") -> None:
    if config:
        p.add_argument(
            "--config",
            type=Path,
            default=None,
            metavar="FILE",
            help="TOML with tune-config tables ([uncertainty], [experiment], ...; see "
            "tuner/tuning/default_study.toml) and analysis tables; default: the embedded study",
        )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help=f"output folder (default runs/{out}-<time>)",
    )


def _add_parallel(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="W",
        help="local worker processes (default: one per core; 1 = in this process)",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run the simulations on a Dask distributed cluster (e.g. tcp://host:8786); "
        "needs dask[distributed]; same results as the local pool",
    )


def _whole(value: int | None, flag: str, minimum: int) -> None:
    if value is not None and value < minimum:
        raise ConfigError(f"{flag}: expected a whole number >= {minimum}, got {value}")


def _cert_options(args: argparse.Namespace) -> CertificateOptions | SampledCertificateOptions:
    """The options of the model ``args.model`` certifies (``--roa-decay``: design only)."""
    _whole(args.samples, "--samples", 0)
    _whole(args.validation_samples, "--validation-samples", 0)
    _whole(args.seed, "--seed", 0)
    kw: dict[str, Any] = {"solver": args.solver, "vertices": not args.no_vertices}
    for key in ("samples", "seed", "validation_samples"):
        if getattr(args, key) is not None:
            kw[key] = getattr(args, key)
    if not kw["vertices"] and kw.get("samples", 256) == 0:
        raise ConfigError("--no-vertices: needs --samples >= 1 (no scenarios otherwise)")
    if args.model == "sampled":
        if args.roa_decay is not None:
            raise ConfigError(
                "--roa-decay: only with --model design (the sampled-loop certificate has no "
                "region-of-attraction part)"
            )
        return SampledCertificateOptions(**kw)
    if args.roa_decay is not None:
        kw["roa_decay"] = args.roa_decay
    return CertificateOptions(**kw)


def _add_cert_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--samples",
        type=int,
        default=None,
        metavar="N",
        help="Sobol scenarios in addition to the box vertices (default 256)",
    )
    p.add_argument("--seed", type=int, default=None, metavar="S", help="seed of those (7)")
    p.add_argument("--no-vertices", action="store_true", help="leave out the 2^d vertices")
    p.add_argument("--solver", choices=SOLVERS, default="CLARABEL", help="SDP solver")
    p.add_argument(
        "--validation-samples",
        type=int,
        default=None,
        metavar="M",
        help="fresh iid box plants checked against the certificate afterwards (2000)",
    )
    p.add_argument(
        "--roa-decay",
        type=float,
        default=None,
        metavar="R",
        help="--model design: decay rate the invariant ellipsoid must guarantee [1/s] (0.01)",
    )


# --------------------------------------------------------------------------- certify
def _add_certify(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "certify",
        help="certify robust stability of a gains file (LMIs) on the sampled loop or the "
        "design model",
        description="Default (--model sampled): the sampled N-mode loop that runs on the rig "
        "([loop] table of --config: modes, rate, filters, gauge), for alpha read from the "
        "strain gauge and from the tip angle: eigenvalues of every box vertex (all "
        "dimensions, modal damping and gauge gain included) and Sobol sample, then a "
        "discrete-time common quadratic Lyapunov function (best decay rate by bisection, "
        "cutting planes, every answer verified in numpy). --model design: the continuous "
        "design model's certificate (Lyapunov LMIs, eq. 45 Hessian, region of attraction). "
        "Exit 0 when certified, 3 when not, 2 on errors.",
    )
    p.add_argument("gains", type=Path, help="gains file (JSON)")
    p.add_argument(
        "--model",
        choices=MODELS,
        default="sampled",
        help="sampled: the sampled N-mode loop (default); design: the continuous design model",
    )
    _add_cert_flags(p)
    _add_common(p, out="certify")
    p.set_defaults(func=_run_certify)


def _run_certify(args: argparse.Namespace) -> int:
    from tuner.analysis.study_kinds import analysis_config, box_for, write_certificate

    opts = _cert_options(args)
    loaded = load_gains_file(args.gains, require_validation=False)
    cfg = analysis_config(args.config)
    box = box_for(cfg, loaded)
    out = _check_out_dir(args.out or default_out_dir("certify"))
    if isinstance(opts, SampledCertificateOptions):
        scert = certify_sampled(
            loaded.K,
            box,
            loop=cfg.loop,
            options=opts,
            nominal=loaded.params,
            progress=_progress,
        )
        _make_out_dir(out)
        write_sampled_certificate(scert, out)
        print(scert.markdown())
        print(f"wrote {out}/")
        return 0 if scert.certified else EXIT_NOT_CERTIFIED
    cert = certify(
        loaded.K,
        loaded.gains,
        box,
        v_max=loaded.voltage_limit_V,
        step=cfg.spec.theta_d,
        options=opts,
        nominal=loaded.params,
        progress=_progress,
    )
    _make_out_dir(out)
    write_certificate(cert, out)
    print(cert.markdown())
    print(f"wrote {out}/")
    return 0 if cert.certified else EXIT_NOT_CERTIFIED


# --------------------------------------------------------------------------- validate
def _parse_spec(items: list[str] | None, limits: dict[str, float]) -> dict[str, float]:
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--spec: expected METRIC=MAX, got {item!r}")
        try:
            limits[name.strip()] = float(value)
        except ValueError:
            raise ConfigError(f"--spec: {name.strip()}: expected a number, got {value!r}") from None
    return limits


def _add_validate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "validate",
        help="Monte Carlo validation of a gains file on fresh plant samples (yield, bound)",
        description="Simulate the gains (and --compare controllers) on N fresh iid plants of "
        "the uncertainty box, report the exact metrics' distributions, the yield against a "
        "spec and the Clopper-Pearson bound on the violation probability.",
    )
    p.add_argument("gains", type=Path, help="gains file (JSON)")
    p.add_argument("--samples", type=int, default=1000, metavar="N", help="plants (1000)")
    p.add_argument("--seed", type=int, default=2027, metavar="S", help="sampling seed (2027)")
    p.add_argument(
        "--spec-settling",
        type=float,
        default=None,
        metavar="S",
        help=f"settling-time limit [s] (default {DEFAULT_LIMITS['settling_time_s']:g})",
    )
    p.add_argument(
        "--spec-alpha-deg",
        type=float,
        default=None,
        metavar="D",
        help=f"peak |alpha| limit [deg] (default {DEFAULT_LIMITS['peak_tip_deflection_deg']:g})",
    )
    p.add_argument(
        "--spec",
        action="append",
        default=None,
        metavar="METRIC=MAX",
        help="another limit, e.g. overshoot_pct=10 or peak_command_V=4.2 (repeatable); with "
        "--fidelity high only the limits given (--spec, --spec-settling, --spec-alpha-deg) "
        "apply, on top of stable and settled",
    )
    p.add_argument(
        "--confidence",
        type=float,
        default=0.99,
        metavar="C",
        help="confidence of the bound on the violation (failure) probability (0.99)",
    )
    p.add_argument(
        "--compare",
        nargs="+",
        default=[],
        metavar="G",
        help="other gains files or built-ins paper, pfl, lqr, on the same plants",
    )
    p.add_argument(
        "--fidelity",
        choices=("design", "high"),
        default="design",
        help="design model (default) or the higher-fidelity loop (tuner.analysis.high_fidelity: "
        "prints a table and PASS/FAIL, exit 3 on a fail: a case unstable, not settled or "
        "outside a given limit)",
    )
    _add_parallel(p)
    _add_common(p, out="validate")
    p.set_defaults(func=_run_validate)


def _run_validate(args: argparse.Namespace) -> int:
    from tuner.analysis.study_kinds import analysis_config, box_for, candidates_for

    _whole(args.samples, "--samples", 1)
    _whole(args.seed, "--seed", 0)
    given: dict[str, float] = {}
    if args.spec_settling is not None:
        given["settling_time_s"] = args.spec_settling
    if args.spec_alpha_deg is not None:
        given["peak_tip_deflection_deg"] = args.spec_alpha_deg
    given = _parse_spec(args.spec, given)
    yield_spec = YieldSpec(limits={**DEFAULT_LIMITS, **given})
    if not 0 < args.confidence < 1:
        raise ConfigError(f"--confidence: must be in (0, 1), got {args.confidence:g}")
    if args.fidelity == "high" and args.compare:
        raise ConfigError("--compare: only with --fidelity design")
    loaded = load_gains_file(args.gains, require_validation=False)
    cfg = analysis_config(args.config)
    box = box_for(cfg, loaded)
    out = _check_out_dir(args.out or default_out_dir("validate"))
    if args.fidelity == "high":
        return _run_validate_high(args, loaded, cfg, box, out, given)
    stem = Path(args.gains).stem
    candidates = candidates_for(
        loaded, args.compare, cfg, name="tuned" if stem == "gains" else stem
    )
    with make_executor(args.workers, args.scheduler) as ex:
        res = run_monte_carlo(
            candidates,
            box,
            samples=args.samples,
            seed=args.seed,
            yield_spec=yield_spec,
            confidence=args.confidence,
            executor=ex,
            progress=_progress,
        )
    _make_out_dir(out)
    _write_mc(res, out)
    print(summary_markdown(res))
    print(f"wrote {out}/")
    return 0


def _run_validate_high(
    args: argparse.Namespace,
    loaded: Any,
    cfg: Any,
    box: Any,
    out: Path,
    given: dict[str, float],
) -> int:
    """``validate --fidelity high``: the high-fidelity loop of the config's [loop] table
    with the default sensors; exit 3 on a fail (tuner.analysis.high_fidelity)."""
    from plant.sensors import SensorSpec
    from tuner.analysis.study_kinds import spec_for
    from tuner.sim.sampled_loop import nominal_scenario

    try:
        hifi = importlib.import_module("tuner.analysis.high_fidelity")
    except ModuleNotFoundError as exc:
        if exc.name not in ("tuner.analysis.high_fidelity", "tuner"):
            raise
        raise ConfigError(
            "--fidelity high: the high-fidelity validation (tuner.analysis.high_fidelity) is not "
            "available in this installation; use --fidelity design"
        ) from None
    fn = hifi.validate_high_fidelity
    params = inspect.signature(fn).parameters
    kwargs: dict[str, Any] = {
        "box": box,
        "samples": args.samples,
        "seed": args.seed,
        "spec": spec_for(cfg, loaded.voltage_limit_V),
        "out": out,
        "progress": _progress,
    }
    if "hifi" in params:
        kwargs["hifi"] = cfg.loop.hifi_spec(nominal_scenario(loaded.params), sensors=SensorSpec())
    for name, value, flag in (
        ("limits", YieldSpec(limits=given) if given else None, "--spec"),
        ("confidence", args.confidence, "--confidence"),
    ):
        if name in params:
            kwargs[name] = value
        elif value is not None and (name != "confidence" or value != 0.99):
            raise ConfigError(
                f"{flag}: this installation's tuner.analysis.high_fidelity does not take it; "
                "drop the "
                "flag or use --fidelity design"
            )
    _make_out_dir(out)
    result = fn(loaded, **kwargs)
    text = result.get("markdown") if isinstance(result, dict) else None
    print(text if text else json.dumps(result, indent=2, default=str))
    print(f"wrote {out}/")
    verdict = result.get("verdict") if isinstance(result, dict) else None
    if isinstance(verdict, dict) and not verdict.get("passed", False):
        return getattr(hifi, "EXIT_FAILED", EXIT_NOT_CERTIFIED)
    return 0


# --------------------------------------------------------------------------- robustness
def _add_robustness(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "robustness",
        help="design-model certificate + Monte Carlo of a gains file against the paper, PFL "
        "and LQR",
        description="Runs certify --model design on the gains file and on the paper's gains, "
        "then validate with --compare paper pfl lqr (design model); writes every file of both "
        "and summary.md. Exit 0 when the gains file is certified on the design model, 3 when "
        "not. For the loop that runs, use certify and validate --fidelity high.",
    )
    p.add_argument("gains", type=Path, help="gains file (JSON)")
    p.add_argument("--samples", type=int, default=1000, metavar="N", help="Monte Carlo plants")
    p.add_argument("--seed", type=int, default=2027, metavar="S", help="Monte Carlo seed")
    _add_parallel(p)
    _add_common(p, out="robustness")
    p.set_defaults(func=_run_robustness)


def _run_robustness(args: argparse.Namespace) -> int:
    from plant._io import atomic_write_text
    from tuner.analysis.study_kinds import (
        analysis_config,
        certificate_options,
        read_tables,
        run_robustness,
    )

    _whole(args.samples, "--samples", 1)
    _whole(args.seed, "--seed", 0)
    loaded = load_gains_file(args.gains, require_validation=False)
    cfg = analysis_config(args.config)
    opts = certificate_options(read_tables(args.config).get("certificate", {}))
    out = _check_out_dir(args.out or default_out_dir("robustness"))
    _make_out_dir(out)
    with make_executor(args.workers, args.scheduler) as ex:
        cert, _, text = run_robustness(
            loaded,
            cfg,
            out,
            cert_options=opts,
            samples=args.samples,
            seed=args.seed,
            executor=ex,
            progress=_progress,
        )
    atomic_write_text(out / "summary.md", "# cltune robustness\n\n" + text)
    print(text)
    print(f"wrote {out}/")
    return 0 if cert.certified else EXIT_NOT_CERTIFIED


# --------------------------------------------------------------------------- pareto
def _add_pareto(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pareto",
        help="Pareto front of specifications: minimum worst-case settling time against the "
        "deflection limit",
        description="Spec objective (default): sweeps spec.peak_alpha_deg_max (--alpha-limits, "
        "default 12 to 2 deg), solving the spec problem at each limit warm-started from its "
        "neighbour, checks each point on a hold-out set and the high-fidelity loop, and plots "
        "the front with the paper, PFL and LQR; writes pareto.json, pareto.md, pareto.png. "
        "With --objective weighted: the epsilon-constraint sweep of the weighted surrogates "
        "(a [pareto] table in --config sets its details; writes heatmaps.png too).",
    )
    p.add_argument(
        "--objective",
        choices=("spec", "weighted"),
        default=None,
        help="spec (default) or weighted (the surrogate sweep)",
    )
    p.add_argument(
        "--alpha-limits",
        type=str,
        default=None,
        metavar="DEG[,DEG...]",
        help="spec sweep: deflection limits [deg] (default 12,10,8,6,4,3,2)",
    )
    p.add_argument(
        "--mode",
        choices=("epsilon,c0", "all", "both"),
        default=None,
        help="which gains are free (default: both modes, or [pareto] modes)",
    )
    p.add_argument("--points", type=int, default=None, metavar="N", help="points per front (15)")
    p.add_argument(
        "--grid", type=int, default=None, metavar="G", help="heat-map cells per axis (25; 0: none)"
    )
    p.add_argument(
        "--cold", action="store_true", help="no warm starts (every point from the start gains)"
    )
    _add_parallel(p)
    _add_common(p, out="pareto")
    p.set_defaults(func=_run_pareto)


def _run_pareto(args: argparse.Namespace) -> int:
    from tuner.analysis.pareto import run_pareto
    from tuner.analysis.study_kinds import (
        analysis_config,
        pareto_config_from_mapping,
        pareto_markdown,
        read_tables,
    )

    cfg = analysis_config(args.config)

    _whole(args.points, "--points", 2)
    _whole(args.grid, "--grid", 0)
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
    pcfg = pareto_config_from_mapping(table, peak_p=cfg.weights.peak_p)
    if (args.objective or cfg.objective) == "spec":
        return _run_spec_pareto(args, cfg)
    out = _check_out_dir(args.out or default_out_dir("pareto"))
    with make_executor(args.workers, args.scheduler) as ex:
        doc = run_pareto(cfg, pcfg, out, executor=ex, progress=_progress)
    print(pareto_markdown(doc))
    print(f"wrote {out}/")
    return 0


def _run_spec_pareto(args: argparse.Namespace, cfg: Any) -> int:
    from tuner.analysis.spec_pareto import (
        DEFAULT_ALPHA_LIMITS,
        run_spec_pareto,
        spec_pareto_markdown,
    )

    limits = DEFAULT_ALPHA_LIMITS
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
    out = _check_out_dir(args.out or default_out_dir("pareto"))
    doc = run_spec_pareto(cfg, out, alpha_limits=limits, progress=_progress)
    print(spec_pareto_markdown(doc))
    print(f"wrote {out}/")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``certify``, ``validate``, ``robustness`` and ``pareto`` to ``cltune``."""
    _add_certify(sub)
    _add_validate(sub)
    _add_robustness(sub)
    _add_pareto(sub)
