"""Studies: a folder with ``config.toml`` and ``README.md``; ``cltune study NAME`` runs it.

A study config names its ``kind`` in ``[study]``. :data:`STUDY_KINDS` is the one registry of
kinds: each is a :class:`StudyKind`, a check ``(config, folder) -> plan`` that refuses a bad
config (unknown tables and keys with the nearest valid name, types, ranges, memory) before
anything is written, and a run ``(plan, folder, out, progress) -> summary``.
``paper_sweeps`` (the paper's figures on the design model) is here; ``robustness``, ``pareto``
and ``sensitivity`` are in :mod:`tuner.analysis.study_kinds`. Paths in a study config (``gains =
"path"``, ``compare``, ``[pareto] optimum``) are relative to the study's folder, not to the
current one. A config string that becomes the name of a file the study writes (a
``[[group]]`` name) must pass :func:`file_stem` first, so every file stays inside the output
folder; a refused config leaves no output folder behind.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import atomic_write_json, atomic_write_text, read_toml
from plant.errors import ConfigError
from plant.parameters import ACTUATOR_LIMIT_V, FlexibleLinkParams
from plant.validation import choice, is_whole, positive, real, shown, whole
from tuner.analysis.study_kinds import (
    check_keys,
    pareto_plan,
    pareto_study,
    robustness_plan,
    robustness_study,
    sensitivity_plan,
    sensitivity_study,
)
from tuner.control.baselines import pfl_law
from tuner.control.cl_gains import GAIN_NAMES, CLGains
from tuner.control.cl_law import cl_law
from tuner.control.linear_law import FRICTION_MODES, LinearLaw
from tuner.plots.common import plot_damping_scan, plot_paper_layout, save_figure
from tuner.progress import counting, shows_bars
from tuner.sim.closed_loop import (
    SimulationResult,
    SimulationSpec,
    closed_loop_poles,
    simulate_batch,
)
from tuner.sim.metrics import METRIC_NAMES
from tuner.tuning.config import experiment_spec

__all__ = [
    "FILE_STEM",
    "STUDIES_DIR",
    "STUDY_KINDS",
    "StudyKind",
    "check_study",
    "file_stem",
    "find_study",
    "load_study_config",
    "run_study",
    "study_kinds",
]

STUDIES_DIR = Path(__file__).resolve().parents[2] / "studies"
"""The repository's ``studies/`` folder (present in a source checkout / editable install)."""

FILE_STEM = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]{0,63}")
"""A name a study may turn into a file name: letters, digits, '-', '_' and '.', not starting
with '.' or '-', 1 to 64 characters; no path separators, so the file stays in its folder."""

Progress = Callable[[str], None]


@dataclass(frozen=True)
class StudyKind:
    """A study kind: ``check(config, folder)`` -> a plan checks the parsed ``config.toml``
    (every table, key, type and range; paths in the config are relative to the study's
    ``folder``) and raises :class:`ConfigError` before anything is written;
    ``run(plan, folder, out, progress)`` -> a short text summary runs the plan into the
    output folder ``out`` (created)."""

    check: Callable[[dict[str, Any], Path], Any]
    run: Callable[[Any, Path, Path, Progress], str]


def file_stem(field: str, value: Any) -> str:
    """``value`` when it is a string that may become a file name (:data:`FILE_STEM`); else a
    :class:`ConfigError` naming ``field``."""
    if not isinstance(value, str) or FILE_STEM.fullmatch(value) is None:
        raise ConfigError(
            f"{field}: expected a file-name stem (letters, digits, '-', '_' and '.', not "
            f"starting with '.' or '-', at most 64 characters), got {value!r}"
        )
    return value


def find_study(name: str) -> Path:
    """The folder of study ``name``: a path to a folder, or a name under ``studies/``."""
    candidate = Path(name)
    if (candidate / "config.toml").is_file():
        return candidate
    folder = STUDIES_DIR / name
    if (folder / "config.toml").is_file():
        return folder
    known = sorted(p.parent.name for p in STUDIES_DIR.glob("*/config.toml"))
    raise ConfigError(
        f"study: no study named {name!r} (a folder with config.toml); "
        f"known: {', '.join(known) or 'none'}"
    )


def load_study_config(folder: Path) -> dict[str, Any]:
    """Parse ``folder/config.toml``; errors name the file."""
    return read_toml(folder / "config.toml", "study config")


def study_kinds() -> tuple[str, ...]:
    """The names of the study kinds (the keys of :data:`STUDY_KINDS`)."""
    return tuple(STUDY_KINDS)


def check_study(name: str) -> tuple[StudyKind, Any, Path]:
    """Check the study ``name`` (:func:`find_study`) without running it: (its kind, its
    plan, its folder); a bad config raises :class:`ConfigError` naming the field."""
    folder = find_study(name)
    config = load_study_config(folder)
    study = config.get("study", {})
    kind = study.get("kind") if isinstance(study, Mapping) else None
    runner = STUDY_KINDS[choice(f"{folder / 'config.toml'}: study.kind", kind, study_kinds())]
    return runner, runner.check(config, folder), folder


def run_study(name: str, out: Path, progress: Progress = lambda _: None) -> str:
    """Run the study ``name`` (:func:`find_study`) into folder ``out`` after
    :func:`check_study` accepted it (a refused config creates no folder); returns a short
    text summary."""
    runner, plan, folder = check_study(name)
    created = [p for p in (out, *out.parents) if not p.exists()]  # deepest first
    out.mkdir(parents=True, exist_ok=True)
    try:
        return runner.run(plan, folder, out, progress)
    except ConfigError:
        for path in created:  # refused before anything was written: leave no folder
            if any(path.iterdir()):
                break
            path.rmdir()
        raise


# ------------------------------------------------------------------ paper_sweeps: the plan
PAPER_TABLES: tuple[str, ...] = (
    "study",
    "experiment",
    "parameters",
    "base_gains",
    "case",
    "group",
    "damping_scan",
)
"""The tables of a paper_sweeps config."""
_CASE_KEYS = {
    "cl": ("c0", "controller", "epsilon", "figure"),
    "pfl": ("controller", "figure", "omega_n", "zeta"),
}
"""The keys of a ``[[case]]`` of each controller."""
_SCAN_POINTS_MAX = 10000


@dataclass(frozen=True)
class PaperPlan:
    """A checked paper_sweeps config: everything the run needs, nothing written yet."""

    spec: SimulationSpec
    params: FlexibleLinkParams
    friction: str
    base: CLGains
    figures: list[int]
    laws: list[LinearLaw]
    ids: list[str]
    short: list[str]
    groups: list[tuple[str, str, list[int]]]
    scan: dict[str, Any] | None


def _paper_plan(config: dict[str, Any], folder: Path) -> PaperPlan:
    """Check a paper_sweeps config (every table, key, type and range) before anything runs
    (the config names no files: ``folder`` is not used)."""
    check_keys(config, PAPER_TABLES, "study config", what="table")
    check_keys(config.get("study", {}), ("kind",), "study")
    spec, params, friction = _experiment(config)
    base = _base_gains(config.get("base_gains", {}))
    cases = config.get("case", [])
    laws, ids, short, figures = _paper_cases(cases, base, params, friction)
    groups = _paper_groups(config.get("group", []), figures)
    scan = config.get("damping_scan")
    return PaperPlan(
        spec=spec,
        params=params,
        friction=friction,
        base=base,
        figures=figures,
        laws=laws,
        ids=ids,
        short=short,
        groups=groups,
        scan=_scan_plan(scan, base) if scan is not None else None,
    )


def _experiment(config: dict[str, Any]) -> tuple[SimulationSpec, FlexibleLinkParams, str]:
    """The ``[experiment]`` (step, record, clamp, friction mode) and ``[parameters]`` of a
    paper_sweeps config (the tune config's rules: :func:`tuner.tuning.config.experiment_spec`)."""
    known = ("dt_s", "duration_s", "friction", "step_deg", "voltage_limit_V")
    exp = check_keys(config.get("experiment", {}), known, "experiment")
    defaults = {"step_deg": 50.0, "duration_s": 4.0, "dt_s": 1e-3}
    spec = experiment_spec({**defaults, "voltage_limit_V": ACTUATOR_LIMIT_V, **exp})
    params = FlexibleLinkParams.from_mapping(config.get("parameters", {}))
    friction = choice("experiment.friction", exp.get("friction", "compensate"), FRICTION_MODES)
    return spec, params, friction


def _base_gains(table: Any) -> CLGains:
    """The ``[base_gains]`` the CL cases start from (the missing ones: the paper's)."""
    given = check_keys(table, GAIN_NAMES, "base_gains")
    values = {k: real(f"base_gains.{k}", v) for k, v in given.items()}
    try:
        return CLGains(**values)
    except ConfigError as exc:
        raise ConfigError(f"base_gains: {exc}") from None


def _scan_plan(scan: Any, base: CLGains) -> dict[str, Any]:
    """The ``[damping_scan]``: the c0 grid (``points`` from ``c0_min`` to ``c0_max``, log
    spaced) and the gains of every (epsilon, c0) on it, each checked against (40)."""
    known = ("c0_max", "c0_min", "epsilon", "points")
    table = check_keys(scan, known, "damping_scan")
    c0_min = positive("damping_scan.c0_min", table.get("c0_min", 0.05))
    c0_max = real("damping_scan.c0_max", table.get("c0_max", 50.0), lo=c0_min, lo_open=True)
    points = whole("damping_scan.points", table.get("points", 60), lo=2, hi=_SCAN_POINTS_MAX)
    epsilons = table.get("epsilon", [base.epsilon])
    if not isinstance(epsilons, list) or not epsilons:
        raise ConfigError(
            f"damping_scan.epsilon: expected a non-empty list of numbers, got {shown(epsilons)}"
        )
    c0s = np.geomspace(c0_min, c0_max, points)
    curves = []
    for j, eps in enumerate(epsilons):
        field = f"damping_scan.epsilon[{j}]"
        eps = real(field, eps)
        try:
            gains = [base.replace(epsilon=eps, c0=float(c)) for c in c0s]
        except ConfigError as exc:
            raise ConfigError(f"{field}: {exc}") from None
        curves.append((eps, gains))
    return {"c0": c0s, "curves": curves}


def _row(
    case_id: str, law: LinearLaw, result: SimulationResult, params: FlexibleLinkParams
) -> dict[str, Any]:
    m = result.metrics().to_dict()
    poles = closed_loop_poles(law, params)
    upper = [(s, z) for s, z in zip(poles.poles, poles.zeta, strict=True) if s.imag >= 0]
    return {
        "case": case_id,
        "controller": law.label,
        **m,
        "K": law.K.tolist(),
        "poles": [[float(s.real), float(s.imag)] for s in poles.poles],
        "min_damping_ratio": float(np.min(poles.zeta)),
        "pole_summary": "; ".join(f"{s.real:.2f}{s.imag:+.2f}j (ζ={z:.3f})" for s, z in upper),
    }


def _fmt(v: float, digits: int = 3) -> str:
    return "inf" if v == math.inf else f"{v:.{digits}f}"


def _markdown_table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| case | controller | settling [s] | overshoot [%] | peak α [deg] | "
        "peak V_cmd [V] | saturated | ITAE [rad s²] | poles (upper half-plane) |"
    )
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        lines.append(
            f"| {r['case']} | {r['controller']} | {_fmt(r['settling_time_s'])} | "
            f"{_fmt(r['overshoot_pct'], 1)} | {_fmt(r['peak_tip_deflection_deg'], 2)} | "
            f"{_fmt(r['peak_command_V'], 1)} | {_fmt(r['saturated_fraction'], 3)} | "
            f"{_fmt(r['itae'], 4)} | {r['pole_summary']} |"
        )
    return "\n".join(lines)


def _csv(rows: list[dict[str, Any]]) -> str:
    keys = ["case", "controller", *METRIC_NAMES, "min_damping_ratio", "pole_summary"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


# --------------------------------------------------------------------------- paper_sweeps
def _paper_sweeps(plan: PaperPlan, folder: Path, out: Path, progress: Progress) -> str:
    """Kind ``paper_sweeps``: every ``[[case]]`` in the paper's layout, the ``[[group]]``
    overlays and the ``[damping_scan]`` of the checked ``plan``; writes the metrics and
    ``summary.md``."""
    spec, params, friction = plan.spec, plan.params, plan.friction
    laws, ids, short = plan.laws, plan.ids, plan.short
    progress(
        f"paper_sweeps: simulating {len(laws)} cases ({spec.duration:g} s at "
        f"{spec.dt * 1e3:g} ms, step {math.degrees(spec.theta_d):g} deg, friction {friction})"
    )
    results = simulate_batch(laws, [params] * len(laws), spec)
    rows = [_row(cid, lw, r, params) for cid, lw, r in zip(ids, laws, results, strict=True)]

    with counting(progress, len(laws), "paper_sweeps: cases") as advance:
        for k, (cid, r, fig) in enumerate(zip(ids, results, plan.figures, strict=True), 1):
            if not shows_bars(progress):
                progress(f"[{k}/{len(laws)}] {cid}: {r.label}")
            save_figure(
                plot_paper_layout(
                    [r], ["tip angle"], title=f"{cid} (simulation, cltune): {r.label}"
                ),
                out / f"fig{fig:02d}.png",
            )
            advance()

    for name, title, members in plan.groups:
        progress(f"group {name}: {len(members)} cases")
        save_figure(
            plot_paper_layout(
                [results[i] for i in members],
                [f"{ids[i]}: {short[i]}" for i in members],
                title=title,
            ),
            out / f"{name}.png",
        )

    if plan.scan is not None:
        progress("damping scan over c0")
        data = _damping_scan(plan.scan, params)
        save_figure(plot_damping_scan(data), out / "damping_vs_c0.png")
        atomic_write_json(out / "damping_vs_c0.json", data)

    atomic_write_json(out / "metrics.json", {"friction": friction, "cases": rows})
    atomic_write_text(out / "metrics.csv", _csv(rows))
    table = _markdown_table(rows)
    atomic_write_text(
        out / "summary.md",
        f"# paper_sweeps (simulation halves of the paper's Figs. 2-11)\n\n"
        f"Step {math.degrees(spec.theta_d):g} deg, {spec.duration:g} s, "
        f"dt {spec.dt:g} s, clamp ±{spec.v_max:g} V, friction `{friction}`, "
        f"Table 1 parameters.\n\n{table}\n",
    )
    return table


def _paper_cases(
    cases: Any, base: CLGains, params: FlexibleLinkParams, friction: str
) -> tuple[list[LinearLaw], list[str], list[str], list[int]]:
    """The law of every ``[[case]]`` (CL gains on ``base``, or PFL), its id ("Fig. N"),
    its short label for the overlays and its figure number; every key checked."""
    if not isinstance(cases, list):
        raise ConfigError("case: expected [[case]] tables")
    if not cases:
        raise ConfigError("case: expected at least one [[case]] table")
    laws: list[LinearLaw] = []
    ids: list[str] = []
    short: list[str] = []
    figures: list[int] = []
    for i, case in enumerate(cases):
        where = f"case[{i}]"
        if not isinstance(case, Mapping):
            raise ConfigError(f"{where}: expected a table, got {shown(case)}")
        controller = choice(f"{where}.controller", case.get("controller", "cl"), ("cl", "pfl"))
        case = check_keys(case, _CASE_KEYS[controller], where)
        fig = case.get("figure")
        if not is_whole(fig) or fig < 1:
            raise ConfigError(
                f"{where}.figure: expected the paper's figure number (a whole number >= 1), "
                f"got {shown(fig)}"
            )
        if fig in figures:  # its figure file would overwrite the earlier one's
            raise ConfigError(f"{where}.figure: figure {fig} is given twice")
        figures.append(fig)
        ids.append(f"Fig. {fig}")
        try:
            if controller == "cl":
                given = {k: real(f"{where}.{k}", case[k]) for k in ("epsilon", "c0") if k in case}
                gains = base.replace(**given)
                laws.append(cl_law(gains, params, friction))
                short.append(f"ε={gains.epsilon:g}, c0={gains.c0:g}")
            else:
                zeta = positive(f"{where}.zeta", case.get("zeta", 0.6))
                omega_n = positive(f"{where}.omega_n", case.get("omega_n", 6.5))
                laws.append(pfl_law(params, zeta=zeta, omega_n=omega_n, friction=friction))
                short.append(laws[-1].label)
        except ConfigError as exc:
            msg = str(exc)
            raise ConfigError(msg if msg.startswith(where) else f"{where}: {msg}") from None
    return laws, ids, short, figures


def _paper_groups(groups: Any, figures: list[int]) -> list[tuple[str, str, list[int]]]:
    """The ``[[group]]`` overlays of a paper_sweeps config, checked before anything runs:
    (name, title, indices of the cases whose ``figure`` the group lists). The name becomes
    ``<name>.png``: a :func:`file_stem`, used once and not the name of another figure the
    study writes (``figNN``, ``damping_vs_c0``)."""
    if not isinstance(groups, list):
        raise ConfigError("group: expected [[group]] tables")
    taken = {f"fig{fig:02d}" for fig in figures} | {"damping_vs_c0"}
    checked: list[tuple[str, str, list[int]]] = []
    for i, group in enumerate(groups):
        where = f"group[{i}]"
        table = check_keys(group, ("figures", "name", "title"), where)
        name = file_stem(f"{where}.name", table.get("name"))
        if name in taken:
            raise ConfigError(f"{where}.name: {name!r} is the name of another figure of the study")
        taken.add(name)
        wanted = table.get("figures", [])
        if not isinstance(wanted, list) or not all(is_whole(f) for f in wanted):
            raise ConfigError(f"{where}.figures: expected a list of figure numbers, got {wanted!r}")
        members = [k for k, fig in enumerate(figures) if fig in wanted]
        if not members:
            raise ConfigError(f"{where}.figures: {wanted!r} match no [[case]] figure")
        unknown = [f for f in wanted if f not in figures]
        if unknown:
            raise ConfigError(
                f"{where}.figures: {unknown!r} is no [[case]] figure (the cases: {figures!r})"
            )
        title = table.get("title", name)
        if not isinstance(title, str):
            raise ConfigError(f"{where}.title: expected a string, got {title!r}")
        checked.append((name, title, members))
    return checked


def _damping_scan(scan: dict[str, Any], params: FlexibleLinkParams) -> dict[str, Any]:
    """Smallest closed-loop damping ratio against c0, for both friction modes and every
    epsilon of the checked ``scan`` (:func:`_scan_plan`; the ``damping_vs_c0.json``
    document)."""
    data: dict[str, Any] = {"c0": scan["c0"].tolist(), "curves": []}
    for friction in ("compensate", "keep"):
        for eps, gains in scan["curves"]:
            zmin = [
                float(np.min(closed_loop_poles(cl_law(g, params, friction), params).zeta))
                for g in gains
            ]
            data["curves"].append({"epsilon": eps, "friction": friction, "min_zeta": zmin})
    return data


STUDY_KINDS: dict[str, StudyKind] = {
    "paper_sweeps": StudyKind(_paper_plan, _paper_sweeps),
    "robustness": StudyKind(robustness_plan, robustness_study),
    "pareto": StudyKind(pareto_plan, pareto_study),
    "sensitivity": StudyKind(sensitivity_plan, sensitivity_study),
}
"""The one registry of study kinds: ``[study] kind`` -> its check and its run."""
