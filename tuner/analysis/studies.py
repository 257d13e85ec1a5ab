"""Studies: a folder with ``config.toml`` and ``README.md``; ``cltune study NAME`` runs it.

A config names its ``kind`` in ``[study]``; each kind is one function here.
"""

from __future__ import annotations

import csv
import importlib
import importlib.util
import io
import math
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from plant._io import atomic_write_json, atomic_write_text
from plant.errors import ConfigError
from plant.parameters import FlexibleLinkParams
from tuner.control.baselines import pfl_law
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.control.linear_law import LinearLaw, check_friction
from tuner.plots.common import plot_paper_layout, save_figure
from tuner.sim.closed_loop import (
    SimulationResult,
    SimulationSpec,
    closed_loop_poles,
    simulate_batch,
)
from tuner.sim.metrics import METRIC_NAMES

__all__ = ["STUDIES_DIR", "find_study", "load_study_config", "run_study", "study_kinds"]

STUDIES_DIR = Path(__file__).resolve().parents[2] / "studies"
"""The repository's ``studies/`` folder (present in a source checkout / editable install)."""

Progress = Callable[[str], None]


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
    path = folder / "config.toml"
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def run_study(name: str, out: Path, progress: Progress = lambda _: None) -> str:
    """Run the study ``name`` into folder ``out``; returns a short text summary."""
    folder = find_study(name)
    config = load_study_config(folder)
    kind = config.get("study", {}).get("kind")
    kinds = study_kinds()
    runner = kinds.get(kind)
    if runner is None:
        raise ConfigError(
            f"{folder}/config.toml: study.kind must be one of {', '.join(kinds)}, got {kind!r}"
        )
    out.mkdir(parents=True, exist_ok=True)
    return runner(config, out, progress)


# --------------------------------------------------------------------------- helpers
def _experiment(config: dict[str, Any]) -> tuple[SimulationSpec, FlexibleLinkParams, str]:
    exp = config.get("experiment", {})
    known = {"step_deg", "duration_s", "dt_s", "voltage_limit_V", "friction"}
    unknown = sorted(set(exp) - known)
    if unknown:
        raise ConfigError(
            f"experiment: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}"
        )
    spec = SimulationSpec(
        theta_d=math.radians(exp.get("step_deg", 50.0)),
        duration=exp.get("duration_s", 4.0),
        dt=exp.get("dt_s", 1e-3),
        v_max=exp.get("voltage_limit_V", 4.2),
    )
    params = FlexibleLinkParams.from_mapping(config.get("parameters", {}))
    return spec, params, check_friction(exp.get("friction", "compensate"))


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
def _paper_sweeps(config: dict[str, Any], out: Path, progress: Progress) -> str:
    spec, params, friction = _experiment(config)
    base = CLGains(**config.get("base_gains", {}))
    cases = config.get("case", [])
    if not cases:
        raise ConfigError("case: expected at least one [[case]] table")
    laws: list[LinearLaw] = []
    ids: list[str] = []
    short: list[str] = []
    for i, case in enumerate(cases):
        fig = case.get("figure")
        if not isinstance(fig, int):
            raise ConfigError(f"case[{i}].figure: expected the paper's figure number, got {fig!r}")
        ids.append(f"Fig. {fig}")
        controller = case.get("controller", "cl")
        if controller == "cl":
            gains = base.replace(**{k: case[k] for k in ("epsilon", "c0") if k in case})
            laws.append(cl_law(gains, params, friction))
            short.append(f"ε={gains.epsilon:g}, c0={gains.c0:g}")
        elif controller == "pfl":
            laws.append(
                pfl_law(
                    params,
                    zeta=case.get("zeta", 0.6),
                    omega_n=case.get("omega_n", 6.5),
                    friction=friction,
                )
            )
            short.append(laws[-1].label)
        else:
            raise ConfigError(f"case[{i}].controller: expected cl or pfl, got {controller!r}")

    progress(
        f"paper_sweeps: simulating {len(laws)} cases ({spec.duration:g} s at "
        f"{spec.dt * 1e3:g} ms, step {math.degrees(spec.theta_d):g} deg, friction {friction})"
    )
    results = simulate_batch(laws, [params] * len(laws), spec)
    rows = [_row(cid, lw, r, params) for cid, lw, r in zip(ids, laws, results, strict=True)]

    for k, (cid, r, case) in enumerate(zip(ids, results, cases, strict=True), 1):
        progress(f"[{k}/{len(cases)}] {cid}: {r.label}")
        name = f"fig{case['figure']:02d}.png"
        save_figure(
            plot_paper_layout([r], ["tip angle"], title=f"{cid} (simulation, cltune): {r.label}"),
            out / name,
        )

    for group in config.get("group", []):
        members = [i for i, c in enumerate(cases) if c["figure"] in group.get("figures", [])]
        if not members:
            raise ConfigError(f"group {group.get('name')!r}: figures match no case")
        progress(f"group {group['name']}: {len(members)} cases")
        save_figure(
            plot_paper_layout(
                [results[i] for i in members],
                [f"{ids[i]}: {short[i]}" for i in members],
                title=group.get("title", group["name"]),
            ),
            out / f"{group['name']}.png",
        )

    scan = config.get("damping_scan")
    if scan:
        progress("damping scan over c0")
        _damping_scan(scan, base, params, out)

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


def _damping_scan(
    scan: dict[str, Any], base: CLGains, params: FlexibleLinkParams, out: Path
) -> None:
    """Smallest closed-loop damping ratio against c0, for both friction modes."""
    c0s = np.geomspace(scan.get("c0_min", 0.05), scan.get("c0_max", 50.0), scan.get("points", 60))
    eps_values = scan.get("epsilon", [base.epsilon])
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    data: dict[str, Any] = {"c0": c0s.tolist(), "curves": []}
    for friction in ("compensate", "keep"):
        for eps in eps_values:
            zmin = [
                float(
                    np.min(
                        closed_loop_poles(
                            cl_law(base.replace(epsilon=eps, c0=float(c)), params, friction), params
                        ).zeta
                    )
                )
                for c in c0s
            ]
            ax.semilogx(
                c0s,
                zmin,
                ls="-" if friction == "compensate" else "--",
                label=f"ε={eps:g}, friction {friction}",
            )
            data["curves"].append({"epsilon": eps, "friction": friction, "min_zeta": zmin})
    ax.axvspan(0.15, 0.25, color="tab:orange", alpha=0.2, label="paper's c0 range 0.15-0.25")
    ax.set_xlabel("damping-injection gain c0 [-]")
    ax.set_ylabel("smallest closed-loop damping ratio ζ [-]")
    ax.set_title("Damping of the unsaturated CL loop (Table 1, a = (108, -100, 101))")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    save_figure(fig, out / "damping_vs_c0.png")
    atomic_write_json(out / "damping_vs_c0.json", data)


_KINDS: dict[str, Callable[[dict[str, Any], Path, Progress], str]] = {
    "paper_sweeps": _paper_sweeps,
}


def study_kinds() -> dict[str, Callable[[dict[str, Any], Path, Progress], str]]:
    """Every study kind: the ones here plus ``STUDY_KINDS`` of :mod:`tuner.analysis.study_kinds`."""
    kinds = dict(_KINDS)
    if importlib.util.find_spec("tuner.analysis.study_kinds") is not None:
        kinds.update(importlib.import_module("tuner.analysis.study_kinds").STUDY_KINDS)
    return kinds
