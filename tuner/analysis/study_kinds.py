"""Analysis studies (``cltune study robustness | pareto | sensitivity``) and their helpers.

A study config is a TOML file with a ``[study]`` table (``kind`` and the study's own keys),
the study's own tables (``[certificate]``, ``[pareto]``,
``[sensitivity]``) and, optionally, the tables of a tune config (``[tune]``,
``[experiment]``, ``[uncertainty]``, ...; see ``tuner/tuning/default_study.toml``), which set the
box, the experiment and, with ``gains = "tune"``, the tune that produces the gains. Paths in
a study config (gains files) are relative to the study's folder.

Each kind is a check ``(config, folder) -> plan`` (``robustness_plan``, ...), which refuses a bad
config before anything is written, and a run ``(plan, folder, out, progress) -> summary``, listed
in the registry :data:`tuner.analysis.studies.STUDY_KINDS`. The parsers of the tables and the
other helpers here are shared with the ``certify``, ``validate``, ``robustness`` and
``pareto`` commands of
:mod:`tuner.cli.analysis`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from plant._io import atomic_write_json, atomic_write_text, read_toml
from plant.errors import ConfigError
from plant.uncertainty import UncertaintyBox
from plant.validation import choice, did_you_mean, shown, whole
from tuner.analysis.certificate import Certificate, CertificateOptions, certify
from tuner.analysis.montecarlo import (
    DEFAULT_CONFIDENCE,
    DEFAULT_SAMPLES,
    DEFAULT_SEED,
    Candidate,
    MonteCarloResult,
    require_monte_carlo_memory,
    run_monte_carlo,
    summary_markdown,
    write_monte_carlo,
)
from tuner.analysis.pareto import ParetoConfig, run_pareto
from tuner.analysis.sensitivity import sensitivities
from tuner.control.baselines import lqr_law, pfl_law
from tuner.control.cl_gains import PAPER_GAINS, CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import LoadedGains, load_gains_file
from tuner.control.linear_law import LinearLaw
from tuner.plots.certificate import plot_poles, plot_region_of_attraction
from tuner.plots.common import save_figure
from tuner.plots.sensitivity import plot_sensitivity
from tuner.sim.closed_loop import SimulationSpec
from tuner.sim.parallel import Executor, make_executor
from tuner.tuning.config import TuneConfig, load_tune_config, montecarlo_settings
from tuner.tuning.objective import TERM_NAMES, ObjectiveWeights

__all__ = [
    "BUILTIN_CONTROLLERS",
    "analysis_config",
    "box_for",
    "candidates_for",
    "certificate_options",
    "certify_gains",
    "check_keys",
    "check_tables",
    "pareto_config_from_mapping",
    "pareto_markdown",
    "pareto_plan",
    "pareto_study",
    "read_tables",
    "robustness_plan",
    "robustness_study",
    "run_robustness",
    "sensitivity_plan",
    "sensitivity_study",
    "spec_for",
    "with_margins",
    "write_certificate",
]

Progress = Callable[[str], None]
BUILTIN_CONTROLLERS: tuple[str, ...] = ("paper", "pfl", "lqr")
"""Names ``--compare`` accepts besides gains files: the paper's gains (eps = 30, c0 = 0.2),
PFL (zeta 0.6, omega_n 6.5 rad/s) and LQR (Q = diag(200, 200, 1, 1), R = 1)."""
OWN_TABLES: tuple[str, ...] = ("study", "certificate", "pareto", "sensitivity")


# --------------------------------------------------------------------------- config
def analysis_config(
    path: str | Path | None = None,
    *,
    document: dict[str, Any] | None = None,
    where: str = "config",
) -> TuneConfig:
    """The tune config of an analysis (default study overlaid by the file / document);
    the analysis tables (``OWN_TABLES``) are left to the caller."""
    return load_tune_config(path, document=document, where=where, extra_tables=OWN_TABLES)


def read_tables(path: str | Path | None) -> dict[str, Any]:
    """The analysis tables of a config file (empty without a file)."""
    if path is None:
        return {}
    doc = read_toml(path, "config file")
    return {k: v for k, v in doc.items() if k in OWN_TABLES}


def box_for(cfg: TuneConfig, loaded: LoadedGains) -> UncertaintyBox:
    """The config's box centred on the gains file's nominal parameters (``rel`` ranges
    are relative to the plant the law was designed for)."""
    return UncertaintyBox.from_spec(cfg.document["uncertainty"], loaded.params)


def spec_for(cfg: TuneConfig, v_max: float) -> SimulationSpec:
    """The config's experiment with the controller's own voltage limit."""
    return dataclasses.replace(cfg.spec, v_max=v_max)


def check_keys(
    table: Any,
    known: Sequence[str],
    where: str,
    *,
    what: str = "key",
    expected: str = "a table",
) -> dict[str, Any]:
    """``table`` as a dict when it is a table whose keys are all ``known``; else a
    :class:`ConfigError` naming ``where``, the unknown keys (``what``: "key", "term") and
    the known ones, in the order given (with the nearest known name of a misspelt one:
    ``"case[0]: unknown key(s) epsilom; did you mean epsilon? known: ..."``)."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: expected {expected}, got {shown(table)}")
    unknown = sorted(map(str, set(table) - set(known)))
    if unknown:
        hint = did_you_mean(unknown, known) or ";"
        raise ConfigError(
            f"{where}: unknown {what}(s) {', '.join(unknown)}{hint} known: {', '.join(known)}"
        )
    return dict(table)


def certificate_options(
    table: Mapping[str, Any], where: str = "certificate", *, options: type = CertificateOptions
) -> Any:
    """The certificate ``options`` (:class:`CertificateOptions`, or
    :class:`~tuner.analysis.certificate.SampledCertificateOptions` for ``cltune certify`` on
    the sampled loop) from a ``[certificate]`` table (unknown keys refused)."""
    known = sorted(f.name for f in dataclasses.fields(options))
    kw = check_keys(table, known, where)
    if isinstance(kw.get("readings"), list):
        kw["readings"] = tuple(kw["readings"])
    return options(**kw)


def pareto_config_from_mapping(
    table: Mapping[str, Any], *, peak_p: int = 8, where: str = "pareto"
) -> ParetoConfig:
    """:class:`~tuner.analysis.pareto.ParetoConfig` from a ``[pareto]`` table (unknown keys
    refused); ``primary`` and ``secondary`` are tables of term weights (the missing terms 0)."""
    known = sorted(f.name for f in dataclasses.fields(ParetoConfig))
    kw: dict[str, Any] = {}
    for key, value in check_keys(table, known, where).items():
        if key in ("primary", "secondary"):
            kw[key] = _weights(value, peak_p, f"{where}.{key}")
        else:
            kw[key] = tuple(value) if isinstance(value, list) else value
    if "primary" not in kw:
        kw["primary"] = ObjectiveWeights(itae=1.0, alpha_peak=0.0, alpha_ise=0.0, peak_p=peak_p)
    if "secondary" not in kw:
        kw["secondary"] = ObjectiveWeights(itae=0.0, alpha_peak=0.5, alpha_ise=0.5, peak_p=peak_p)
    return ParetoConfig(**kw)


def _weights(table: Any, peak_p: int, where: str) -> ObjectiveWeights:
    """Term weights from a table (``itae``, ``alpha_peak``, ...; the missing ones 0)."""
    weights = check_keys(table, TERM_NAMES, where, what="term", expected="a table of term weights")
    try:
        return ObjectiveWeights(**({n: 0.0 for n in TERM_NAMES} | weights), peak_p=peak_p)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def candidates_for(
    loaded: LoadedGains,
    compare: Sequence[str],
    cfg: TuneConfig,
    name: str = "tuned",
    *,
    folder: Path | None = None,
) -> list[Candidate]:
    """The gains file under test, then each ``compare`` entry: a built-in name
    (:data:`BUILTIN_CONTROLLERS`) or the path of another gains file (relative to ``folder``
    when given, else to the current folder)."""
    out = [
        Candidate(
            name,
            cl_law(loaded.gains, loaded.params, loaded.friction),
            spec_for(cfg, loaded.voltage_limit_V),
        )
    ]
    seen = {name}
    for item in compare:
        if item in BUILTIN_CONTROLLERS:
            key = item
            law = _builtin_law(item, loaded)
            spec = spec_for(cfg, loaded.voltage_limit_V)
        else:
            other = load_gains_file(_in_folder(folder, item), require_validation=False)
            key = Path(item).stem if Path(item).stem not in seen else str(item)
            law = cl_law(other.gains, other.params, other.friction)
            spec = spec_for(cfg, other.voltage_limit_V)
        if key in seen:
            raise ConfigError(f"compare: {item!r} is given twice")
        seen.add(key)
        out.append(Candidate(key, law, spec))
    return out


def _builtin_law(name: str, loaded: LoadedGains) -> LinearLaw:
    """The built-in controller ``name`` for the gains file's plant and friction mode."""
    if name == "paper":
        return cl_law(PAPER_GAINS, loaded.params, loaded.friction)
    if name == "pfl":
        return pfl_law(loaded.params, friction=loaded.friction)
    return lqr_law(loaded.params)


def _in_folder(folder: Path | None, path: str | Path) -> Path:
    """``path`` relative to ``folder`` (a study's folder); an absolute path as it is."""
    return Path(path) if folder is None else folder / path


# --------------------------------------------------------------------------- outputs
def write_certificate(cert: Certificate, out: Path, suffix: str = "") -> list[str]:
    """``certificate{suffix}.json`` / ``.md`` and the poles / region-of-attraction figures."""
    out.mkdir(parents=True, exist_ok=True)
    names = [
        f"certificate{suffix}.json",
        f"certificate{suffix}.md",
        f"certificate_poles{suffix}.png",
        f"certificate_roa{suffix}.png",
    ]
    atomic_write_json(out / names[0], cert.document())
    atomic_write_text(out / names[1], "# Robustness certificate\n\n" + cert.markdown() + "\n")
    save_figure(plot_poles(cert), out / names[2])
    save_figure(plot_region_of_attraction(cert), out / names[3])
    return names


def certify_gains(
    loaded: LoadedGains,
    cfg: TuneConfig,
    box: UncertaintyBox,
    options: CertificateOptions,
    *,
    gains: CLGains | None = None,
    progress: Progress = lambda _: None,
) -> Certificate:
    """The certificate over ``box`` of the gains file's law, or of ``gains`` on the file's
    plant and friction mode: the file's voltage limit [V] and nominal plant, the config's
    step [rad]."""
    K = loaded.K if gains is None else cl_law(gains, loaded.params, loaded.friction).K
    return certify(
        K,
        loaded.gains if gains is None else gains,
        box,
        v_max=loaded.voltage_limit_V,
        step=cfg.spec.theta_d,
        options=options,
        nominal=loaded.params,
        progress=progress,
    )


def with_margins(res: MonteCarloResult, loaded: LoadedGains, cfg: TuneConfig) -> MonteCarloResult:
    """``res`` with the worst disk and delay margins of the gains under test on the loop that
    runs (``cfg.loop``, both readings) over the same plants, against the margins of the
    specification ``res`` judges by (:func:`tuner.analysis.margin_study.margin_summary`;
    ``margins`` in montecarlo.json, part of the verdict)."""
    from tuner.analysis.margin_study import margin_summary

    sets = {"samples": res.box.scenarios_at_unit(res.unit)}
    judged = dataclasses.replace(cfg, specification=res.specification)
    return dataclasses.replace(res, margins=margin_summary(loaded.K, judged, sets))


def run_robustness(
    loaded: LoadedGains,
    cfg: TuneConfig,
    out: Path,
    *,
    compare: Sequence[str] = BUILTIN_CONTROLLERS,
    cert_options: CertificateOptions | None = None,
    certify_also: Sequence[str] = ("paper",),
    samples: int = DEFAULT_SAMPLES,
    seed: int = DEFAULT_SEED,
    confidence: float = DEFAULT_CONFIDENCE,
    executor: Executor | None = None,
    progress: Progress = lambda _: None,
    folder: Path | None = None,
) -> tuple[Certificate, MonteCarloResult, str]:
    """Certificate of the gains (and of ``certify_also`` built-ins) plus a Monte Carlo
    comparison with ``compare`` (gains files relative to ``folder`` when given); writes
    everything to ``out``; returns a markdown summary."""
    box = box_for(cfg, loaded)
    cert_options = cert_options or CertificateOptions()
    progress("robustness: certificate of the gains under test")
    cert = certify_gains(loaded, cfg, box, cert_options, progress=progress)
    write_certificate(cert, out)
    others: dict[str, Certificate] = {}
    for name in certify_also:
        if name != "paper":
            raise ConfigError(f"certify_also: only 'paper' is supported, got {name!r}")
        progress("robustness: certificate of the paper's gains")
        others[name] = certify_gains(
            loaded, cfg, box, cert_options, gains=PAPER_GAINS, progress=progress
        )
        write_certificate(others[name], out, f"_{name}")
    mc = run_monte_carlo(
        candidates_for(loaded, compare, cfg, folder=folder),
        box,
        samples=samples,
        seed=seed,
        specification=cfg.specification,
        spec_source="the study's [spec]",
        confidence=confidence,
        executor=executor,
        progress=progress,
    )
    mc = with_margins(mc, loaded, cfg)
    write_monte_carlo(mc, out)
    lines = ["## Certificate (gains under test)", "", cert.markdown(), ""]
    for name, c in others.items():
        lines += [f"## Certificate ({name})", "", c.markdown(), ""]
    lines += ["## Monte Carlo", "", summary_markdown(mc), ""]
    return cert, mc, "\n".join(lines)


# --------------------------------------------------------------------------- studies
def check_tables(config: Mapping[str, Any], own: Sequence[str], kind: str) -> None:
    """Refuse an analysis table (:data:`OWN_TABLES`) that is not one of the kind's ``own``
    (the tune config's tables are :func:`analysis_config`'s to check)."""
    for table in OWN_TABLES:
        if table in config and table not in own:
            raise ConfigError(
                f"study config: [{table}] is not a table of a {kind} study (its tables: "
                f"{', '.join(own)} and those of a tune config)"
            )


def _executor_args(study: Mapping[str, Any]) -> tuple[int | None, str | None]:
    """``study.workers`` (a whole number >= 1) and ``study.scheduler`` (an address), checked
    (the executor starts only when the study runs)."""
    workers = study.get("workers")
    if workers is not None:
        workers = whole("study.workers", workers, lo=1)
    scheduler = study.get("scheduler") or None
    if scheduler is not None and not isinstance(scheduler, str):
        raise ConfigError(f"study.scheduler: expected an address string, got {shown(scheduler)}")
    return workers, scheduler


def _names(field: str, value: Any, choices: Sequence[str] | None = None) -> list[str]:
    """A list of names (each one of ``choices`` when given)."""
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{field}: expected a list of names, got {shown(value)}")
    if choices is not None:
        for i, name in enumerate(value):
            choice(f"{field}[{i}]", name, choices)
    return value


def _gains_source(study: Mapping[str, Any], folder: Path) -> LoadedGains | None:
    """The gains a study analyses: None for ``gains = "tune"`` (the study tunes first), else
    the gains file at that path, relative to the study's ``folder``, loaded now."""
    source = study.get("gains", "tune")
    if source == "tune":
        return None
    if not isinstance(source, str):
        raise ConfigError(f'study.gains: expected "tune" or a gains file path, got {source!r}')
    return load_gains_file(_in_folder(folder, source), require_validation=False)


def _gains_from(
    loaded: LoadedGains | None, cfg: TuneConfig, out: Path, progress: Progress
) -> LoadedGains:
    """The checked gains file, or (None: ``gains = "tune"``) the tune's, into ``out/tune``."""
    if loaded is not None:
        return loaded
    from tuner.tuning.job import run_tune_job

    progress('study: tuning first (gains = "tune")')
    outcome = run_tune_job(cfg, out / "tune", progress=progress)
    if not outcome.shipped or not (out / "tune" / "gains.json").exists():
        raise ConfigError(f"study: the tune failed ({outcome.summary}); no gains to analyse")
    return load_gains_file(out / "tune" / "gains.json", require_validation=False)


def robustness_plan(config: dict[str, Any], folder: Path) -> dict[str, Any]:
    """Check a robustness config (every table, key, type, range and memory estimate) before
    anything runs; returns what :func:`robustness_study` needs."""
    check_tables(config, ("study", "certificate"), "robustness")
    known = ("certify_also", "compare", "gains", "kind", "scheduler", "workers")
    study = check_keys(config.get("study", {}), known, "study")
    cfg = analysis_config(document=config, where="study config")
    mc = montecarlo_settings(cfg.document["montecarlo"])
    compare = _names("study.compare", study.get("compare", list(BUILTIN_CONTROLLERS)))
    samples = mc["samples"]
    require_monte_carlo_memory(samples, 1 + len(compare), field="montecarlo.samples")
    cert_opts = certificate_options(config.get("certificate", {}))
    cert_opts.require_memory()
    return {
        "cfg": cfg,
        "cert_options": cert_opts,
        "compare": compare,
        "certify_also": _names(
            "study.certify_also", study.get("certify_also", ["paper"]), ("paper",)
        ),
        "samples": samples,
        "seed": mc["seed"],
        "confidence": mc["confidence"],
        "executor": _executor_args(study),
        "gains": _gains_source(study, folder),
    }


def robustness_study(plan: dict[str, Any], folder: Path, out: Path, progress: Progress) -> str:
    """Kind ``robustness``: :func:`run_robustness` on the study's gains (the checked
    :func:`robustness_plan`); writes ``summary.md``."""
    cfg = plan["cfg"]
    loaded = _gains_from(plan["gains"], cfg, out, progress)
    with make_executor(*plan["executor"]) as ex:
        _, _, text = run_robustness(
            loaded,
            cfg,
            out,
            compare=plan["compare"],
            cert_options=plan["cert_options"],
            certify_also=plan["certify_also"],
            samples=plan["samples"],
            seed=plan["seed"],
            confidence=plan["confidence"],
            executor=ex,
            progress=progress,
            folder=folder,
        )
    g = loaded.gains
    head = (
        f"# Study `robustness`\n\nGains: a = ({g.a1:.6g}, {g.a2:.6g}, {g.a3:.6g}), "
        f"eps = {g.epsilon:.6g}, c0 = {g.c0:.6g} (friction `{loaded.friction}`, "
        f"±{loaded.voltage_limit_V:g} V). Figures: `certificate_poles*.png`, "
        "`certificate_roa*.png`, `montecarlo_hist.png`, `montecarlo_ecdf.png`, "
        "`montecarlo_yield.png`.\n\n"
    )
    atomic_write_text(out / "summary.md", head + text)
    return text


def pareto_plan(config: dict[str, Any], folder: Path) -> dict[str, Any]:
    """Check a pareto config before anything runs (``[pareto] optimum``, a gains file, is
    relative to the study's folder)."""
    check_tables(config, ("study", "pareto"), "pareto")
    study = check_keys(config.get("study", {}), ("kind", "scheduler", "workers"), "study")
    cfg = analysis_config(document=config, where="study config")
    pcfg = pareto_config_from_mapping(config.get("pareto", {}), peak_p=cfg.weights.peak_p)
    if pcfg.optimum not in ("tune", "none"):
        pcfg = dataclasses.replace(pcfg, optimum=str(_in_folder(folder, pcfg.optimum)))
    return {"cfg": cfg, "pareto": pcfg, "executor": _executor_args(study)}


def pareto_study(plan: dict[str, Any], folder: Path, out: Path, progress: Progress) -> str:
    """Kind ``pareto``: :func:`tuner.analysis.pareto.run_pareto` of the checked
    :func:`pareto_plan`; writes ``summary.md``."""
    with make_executor(*plan["executor"]) as ex:
        doc = run_pareto(plan["cfg"], plan["pareto"], out, executor=ex, progress=progress)
    text = pareto_markdown(doc)
    atomic_write_text(
        out / "summary.md",
        "# Study `pareto`\n\nFigures: `pareto.png` (fronts), `heatmaps.png` ((eps, c0) "
        "maps).\n\n" + text + "\n",
    )
    return text


def pareto_markdown(doc: Mapping[str, Any]) -> str:
    """Table of the non-dominated points of a ``pareto.json`` document."""

    def fmt(v: float) -> str:
        return "inf" if v == math.inf or v == "inf" else f"{v:.3f}"

    lines = [
        f"{len(doc['points'])} non-dominated points ({len(doc['rejected'])} rejected), "
        f"aggregation {doc['settings']['aggregate']}, {doc['settings']['scenarios']} scenarios.",
        "",
        "| mode | # | eps bound on f2 | f1 (settling surr.) | f2 (deflection surr.) "
        "| worst settling [s] | worst peak α [deg] | worst peak V_cmd [V] "
        "| gains (a2, a3, eps, c0) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for p in doc["points"]:
        g, ex, ob = p["gains"], p["exact_worst"], p["objectives"]
        lines.append(
            f"| {p['mode']} | {p['index']} | {fmt(p['epsilon'])} | "
            f"{ob['settling_surrogate_f1']:.4f} | {ob['deflection_surrogate_f2']:.4f} | "
            f"{fmt(ex['worst_settling_time_s'])} | {ex['worst_peak_tip_deflection_deg']:.2f} | "
            f"{ex['worst_peak_command_V']:.2f} | {g['a2']:.4g}, {g['a3']:.4g}, "
            f"{g['epsilon']:.4g}, {g['c0']:.4g} |"
        )
    for name, d in doc["paper"].items():
        ex = d["exact_worst"]
        lines.append(
            f"| {name} | - | - | - | - | {fmt(ex['worst_settling_time_s'])} | "
            f"{ex['worst_peak_tip_deflection_deg']:.2f} | {ex['worst_peak_command_V']:.2f} | "
            f"-100, 101, {d['gains']['epsilon']:g}, {d['gains']['c0']:g} |"
        )
    return "\n".join(lines)


def sensitivity_plan(config: dict[str, Any], folder: Path) -> dict[str, Any]:
    """Check a sensitivity config before anything runs."""
    check_tables(config, ("study", "sensitivity"), "sensitivity")
    study = check_keys(config.get("study", {}), ("compare_paper", "gains", "kind"), "study")
    sens = check_keys(config.get("sensitivity", {}), ("clamp",), "sensitivity")
    compare_paper = study.get("compare_paper", True)
    if not isinstance(compare_paper, bool):
        raise ConfigError(
            f"study.compare_paper: expected true or false, got {shown(compare_paper)}"
        )
    return {
        "clamp": choice("sensitivity.clamp", sens.get("clamp", "smooth"), ("smooth", "exact")),
        "compare_paper": compare_paper,
        "cfg": analysis_config(document=config, where="study config"),
        "gains": _gains_source(study, folder),
    }


def sensitivity_study(plan: dict[str, Any], folder: Path, out: Path, progress: Progress) -> str:
    """Kind ``sensitivity``: elasticities of the surrogate terms to the plant parameters for
    the study's gains (and the paper's) of the checked :func:`sensitivity_plan`; writes
    ``sensitivity.json``, the figures and ``summary.md``."""
    cfg, clamp = plan["cfg"], plan["clamp"]
    loaded = _gains_from(plan["gains"], cfg, out, progress)
    spec = cfg.smooth_spec if clamp == "smooth" else cfg.spec
    spec = dataclasses.replace(spec, v_max=loaded.voltage_limit_V)
    box = box_for(cfg, loaded)
    runs = {"tuned": cl_law(loaded.gains, loaded.params, loaded.friction).K}
    if plan["compare_paper"]:
        runs["paper"] = cl_law(PAPER_GAINS, loaded.params, loaded.friction).K
    doc: dict[str, Any] = {}
    parts = []
    for name, K in runs.items():
        progress(f"sensitivity: {name} gains, CasADi AD of the surrogate terms")
        res = sensitivities(K, box, spec, peak_p=cfg.weights.peak_p, at=loaded.params)
        doc[name] = res.document()
        save_figure(
            plot_sensitivity(
                res,
                f"Sensitivity of the surrogates to the plant parameters, {name} gains "
                f"(nominal plant, {clamp} clamp; red: the term grows with p)",
            ),
            out / f"sensitivity_{name}.png",
        )
        parts += [f"## {name} gains", "", res.markdown(), ""]
    atomic_write_json(out / "sensitivity.json", doc)
    text = "\n".join(parts)
    atomic_write_text(
        out / "summary.md",
        "# Study `sensitivity`\n\nElasticities d ln(term) / d ln(p) of the tuning surrogates "
        "at the nominal plant (CasADi AD; K fixed). Figures: `sensitivity_*.png`.\n\n" + text,
    )
    return text
