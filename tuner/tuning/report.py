"""The text of the ``cltune tune`` reports: ``report.md`` of both jobs and their tables.

:func:`tune_report` writes the weighted job's report (:mod:`tuner.tuning.job`),
:func:`spec_report` the spec job's (:mod:`tuner.tuning.spec_job`); both end with the
stability gate and :func:`loop_check_markdown`, the table of every law on the loop that runs.
:func:`comparison_markdown` and :func:`lead_table` are the tables the command line prints.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from tuner.control.gains_format import disk_guarantee, recorded_margins
from tuner.progress import format_yield
from tuner.sim.margins import DELAY_MAX_SAMPLES
from tuner.tuning.config import TuneConfig
from tuner.tuning.hifi_check import HIFI_MODES
from tuner.tuning.shipping import FAILED_PREFIX, Shipment
from tuner.tuning.specification import SPEC_COLUMNS

if TYPE_CHECKING:
    from tuner.tuning.optimiser import TuneResult
    from tuner.tuning.spec_search import SpecTuneResult

__all__ = [
    "binding_summary",
    "comparison_markdown",
    "family_limits",
    "fmt",
    "lead_table",
    "limit_rows",
    "limits_markdown",
    "loop_check_markdown",
    "model_name",
    "spec_report",
    "tune_report",
]

SPEC_ROWS: dict[str, tuple[str, int]] = {
    "settling_time_s": ("settling time [s]", 3),
    "overshoot_pct": ("overshoot [%]", 2),
    "peak_tip_deflection_deg": ("peak deflection, true [deg]", 2),
    "peak_alpha_read_deg": ("peak deflection, gauge [deg]", 2),
    "peak_command_V": ("peak command before the clamp [V]", 2),
}
"""Label and decimals of each spec column in :func:`lead_table`."""
SET_NAMES = {"tuning": "tuning set", "holdout": "hold-out", "high_fidelity": "high fidelity"}
FAILED_NOTE = (
    f"This run shipped no gains, so its files carry the prefix `{FAILED_PREFIX}`; a "
    "`gains.json`, `report.md` or `metrics.json` in this folder is an earlier run's."
)
"""The line under the title of a failed run's report (docs/tuning.md, 'Files and failure')."""


def fmt(v: float, digits: int = 3) -> str:
    """``v`` with ``digits`` decimals, or ``inf``."""
    return "inf" if v == math.inf else f"{v:.{digits}f}"


def model_name(cfg: TuneConfig) -> str:
    """The model the study tunes and evaluates on."""
    return cfg.loop.label if cfg.loop_model == "sampled" else "continuous design model"


def loop_check_markdown(table: dict[str, Any]) -> str:
    """Worst spectral radius and decay rate of every law on the loop that runs."""
    lines = [
        "| controller | verdict | worst ρ (gauge) | decay [1/s] | worst ρ (tip) | decay [1/s] |",
        "|---|---|---|---|---|---|",
    ]
    for name, e in table.items():
        c = e["loop_check"]
        r, d = c["worst_spectral_radius"], c["worst_decay_rate_per_s"]
        lines.append(
            f"| {name} | {'stable' if c['verdict'] == 'pass' else '**UNSTABLE**'} | "
            f"{r['gauge']:.6f} | {d['gauge']:+.3f} | {r['tip']:.6f} | {d['tip']:+.3f} |"
        )
    counts = next(iter(table.values()))["loop_check"]["scenarios"] if table else {}
    where = ", ".join(f"{v} {k}" for k, v in counts.items())
    return "\n".join(lines) + f"\n\nChecked on {where} (exact eigenvalues)."


# --------------------------------------------------------------------------- weighted job
def comparison_markdown(table: dict[str, dict[str, Any]], set_name: str) -> str:
    """The weighted job's table: every law's exact metrics on one scenario set."""
    head = (
        "| controller | nominal settling [s] | worst settling [s] | settled | "
        "worst overshoot [%] | worst peak α [deg] | worst peak V_cmd [V] | "
        "worst saturated | median settling [s] |"
    )
    lines = [head, "|" + "---|" * 9]
    for name, e in table.items():
        s = e.get(set_name)
        if not s:
            continue
        lines.append(
            f"| {name}: {e['label']} | {fmt(e['nominal']['settling_time_s'])} | "
            f"{fmt(s['settling_time_s']['worst'])} | {_settled(s)} | "
            f"{fmt(s['overshoot_pct']['worst'], 1)} | "
            f"{fmt(s['peak_tip_deflection_deg']['worst'], 2)} | "
            f"{fmt(s['peak_command_V']['worst'], 1)} | "
            f"{fmt(s['saturated_fraction']['worst'], 3)} | "
            f"{fmt(s['settling_time_s']['median'])} |"
        )
    return "\n".join(lines)


def tune_report(
    cfg: TuneConfig,
    results: dict[str, TuneResult],
    table: dict[str, Any],
    shipment: Shipment,
    *,
    tuned_key: str,
    fine: dict[str, float],
    n_holdout: int,
    elapsed: float,
) -> str:
    """``report.md`` of the weighted job: the study, each mode's solve, which gains ship
    (and why), the exact metrics on the tuning and hold-out sets, the integration check
    (``fine``: the nominal metrics at dt/4 of the design model; empty: none)."""
    model = model_name(cfg)
    lines = [f"# cltune tune report ({cfg.mode}, {cfg.aggregate})", ""]
    if shipment.name is None:
        lines += [FAILED_NOTE, ""]
    lines.append(
        f"Tuned and evaluated on the **{model}**. Step "
        f"{math.degrees(cfg.spec.theta_d):g} deg, {cfg.spec.duration:g} s, clamp "
        f"±{cfg.spec.v_max:g} V, friction `{cfg.friction}`; {cfg.scenarios} scenarios "
        f"({cfg.sampler}, seed {cfg.seed}{', + corners' if cfg.corners else ''}); hold-out "
        f"{n_holdout} (seed {cfg.holdout_seed}). Total time {elapsed:.1f} s."
    )
    lines += ["", "## Solver", ""] + [_solver_line(mode, r) for mode, r in results.items()]
    lines += ["", "## Which gains ship", ""]
    lines.append(
        "Gains ship only if the loop that runs — the "
        f"{cfg.loop.label.replace('alpha from the strain gauge', 'alpha from the gauge')} — "
        "is stable (spectral radius < 1) for every hold-out scenario and every box corner, "
        "with alpha read by the strain gauge and by the true tip angle."
    )
    lines.append("")
    lines += [f"- {line}" for line in shipment.notes]
    lines.append(_tune_verdict(results[cfg.mode], table, tuned_key, shipment))
    lines += ["", loop_check_markdown(table), ""]
    lines.append(
        "The optimiser minimises smooth surrogates (ITAE for settling, the L^"
        f"{cfg.weights.peak_p} norm of alpha for its peak, ISE of alpha) with the smooth "
        f"clamp; every number below is the exact metric with the exact clamp on the {model} "
        "(settled: inside the 2 % band for the hold time before the record ends)."
    )
    for set_name, title in (("tuning", "Tuning scenarios"), ("holdout", "Hold-out scenarios")):
        if set_name == "holdout" and not n_holdout:
            continue
        lines += ["", f"## {title} ({model})", "", comparison_markdown(table, set_name)]
    if fine and tuned_key in table:
        lines += ["", *_integration_check(cfg, fine, table[tuned_key]["nominal"])]
    if tuned_key in table:  # the figures of the tuned law (job._figures)
        prefix = FAILED_PREFIX if shipment.name is None else ""
        lines += ["", f"Figures: `{prefix}response_nominal.png`, `{prefix}envelope.png`."]
    lines.append("")
    return "\n".join(lines)


def _solver_line(mode: str, r: TuneResult) -> str:
    """One mode's solve: status, message, iterations, time, the gains."""
    g = r.gains
    gtxt = ", ".join(f"{k}={v:.6g}" for k, v in g.to_dict().items()) if g else "none"
    return (
        f"- **{mode}**: {'success' if r.success else 'FAILED'} ({r.status}); "
        f"{r.message}; {r.iterations} iterations, {r.time_s:.1f} s, "
        f"{'JIT' if r.jit else 'VM'}; gains: {gtxt}"
    )


def _tune_verdict(main: TuneResult, table: dict[str, Any], key: str, shipment: Shipment) -> str:
    """The weighted report's verdict line: which file to use, or why none was written."""
    shipped = key in table and table[key]["loop_check"]["verdict"] == "pass"
    if shipped and shipment.written:
        return f"\n**use these gains: gains.json** ({key})."
    if shipped:
        return f"\ngains.json NOT replaced: {shipment.kept}."
    if not main.success:
        return f"\n**No feasible gains: {main.message}. No gains file was written.**"
    return "\n**No tuned gains pass the check on the loop that runs. No gains file was written.**"


def _integration_check(cfg: TuneConfig, fine: dict[str, float], coarse: dict[str, Any]) -> list:
    """The design model's step-halving check: the nominal metrics at dt/4 against dt."""
    return [
        "## Integration check (design model)",
        "",
        f"Nominal metrics of the tuned gains at dt/4 = {cfg.spec.dt / 4 * 1e3:g} ms: "
        f"settling {fmt(fine['settling_time_s'])} s "
        f"(vs {fmt(coarse['settling_time_s'])}), "
        f"peak α {fine['peak_tip_deflection_deg']:.4f} deg "
        f"(vs {coarse['peak_tip_deflection_deg']:.4f}).",
    ]


# --------------------------------------------------------------------------- spec job
def _cell(summary: dict[str, Any] | None, col: str, digits: int) -> str:
    """Worst (median) of one spec column, or a dash where the set was not checked."""
    if summary is None:
        return "—"
    w, m = summary["worst"][col], summary["median"][col]

    def f(v: float) -> str:
        return f"{v:.{digits}f}" if math.isfinite(v) else "not settled"

    return f"{f(w)} ({f(m)})"


def _spec_limits(cfg: TuneConfig) -> dict[str, str]:
    """The 'spec' column of :func:`lead_table`."""
    spec = cfg.specification
    settling = (
        "minimise" if not math.isfinite(spec.settling_s_max) else f"≤ {spec.settling_s_max:g}"
    )
    return {
        "settling_time_s": settling,
        "overshoot_pct": f"≤ {spec.overshoot_pct_max:g}",
        "peak_tip_deflection_deg": f"≤ {spec.peak_alpha_deg_max:g}",
        "peak_alpha_read_deg": f"≤ {spec.peak_alpha_deg_max:g}",
        # the law's K . e before the clamp; the spec sets no limit (the amplifier gets at
        # most the clamp), so the row shows the effort asked, not a breach
        "peak_command_V": f"none (applied ≤ {cfg.spec.v_max:g})",
    }


def lead_table(cfg: TuneConfig, table: dict[str, Any], tuned: str) -> str:
    """Spec, then worst (median) of the tuned gains on tuning / hold-out / high fidelity,
    and of the paper's gains and LQR on hold-out / high fidelity."""
    cols = [
        (tuned, "tuning"),
        (tuned, "holdout"),
        (tuned, "high_fidelity"),
        ("paper eps=30", "holdout"),
        ("paper eps=30", "high_fidelity"),
        ("LQR", "holdout"),
        ("LQR", "high_fidelity"),
    ]
    head = ["quantity", "spec"]
    head += [f"{'tuned' if k == tuned else k} · {SET_NAMES[s]}" for k, s in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    limits = _spec_limits(cfg)
    summaries = [table.get(k, {}).get(s) for k, s in cols]
    for c in SPEC_COLUMNS:
        label, digits = SPEC_ROWS[c]
        cells = [_cell(sm, c, digits) for sm in summaries]
        lines.append(f"| {label} | {limits[c]} | " + " | ".join(cells) + " |")
    settled = ["—" if sm is None else _settled(sm) for sm in summaries]
    lines.append("| settled | 100.0% | " + " | ".join(settled) + " |")
    verdict = ["—" if sm is None else ("**met**" if sm["met"] else "not met") for sm in summaries]
    lines += _margin_rows(cfg, table, cols)
    lines.append("| spec | | " + " | ".join(verdict) + " |")
    return (
        "\n".join(lines)
        + "\n\nCells: worst (median) over the records (every scenario at every step size)."
        + (
            " Margins (loop broken at the plant input, docs/margins.md), both alpha readings: "
            "the tuned gains' worst over the hold-out set, the box corners and a worst-case "
            "search of the box; the references' over the hold-out set."
            if any("margins" in table.get(k, {}) for k, _ in cols)
            else ""
        )
    )


def _margin_rule(cfg: TuneConfig) -> str:
    """The margins part of the ship rule ('' when the spec asks for none)."""
    spec = cfg.specification
    parts = []
    if spec.disk_margin_min > 0:
        parts.append(f"a disk margin of at least {spec.disk_margin_min:g}")
    if spec.delay_margin_s_min > 0:
        parts.append(f"a delay margin of at least {spec.delay_margin_s_min * 1e3:g} ms")
    if not parts:
        return ""
    return (
        ", and keeps " + " and ".join(parts) + " there and at the worst plant a local search "
        "of the box finds (both readings)"
    )


def _periods(n: float) -> str:
    """``n`` loop periods in words ("1 loop period", "2.5 loop periods")."""
    return f"{n:g} loop period" + ("" if n == 1 else "s")


def _margin_rows(cfg: TuneConfig, table: dict[str, Any], cols: list[tuple[str, str]]) -> list[str]:
    """The disk-margin and delay-margin rows of :func:`lead_table`, in each law's hold-out
    column."""
    spec, dt = cfg.specification, cfg.loop.dt
    if not any("margins" in table.get(k, {}) for k, _ in cols):
        return []
    disk, delay = [], []
    for k, s in cols:
        rec = table.get(k, {}).get("margins")
        if rec is None or s != "holdout":
            disk.append("—")
            delay.append("—")
            continue
        w = recorded_margins({"margins": rec})
        a = w["disk"]
        db, deg = disk_guarantee(a)
        disk.append(f"{a:.3f} (±{db:.2f} dB, ±{deg:.1f}°)" if a > 0 else "0 (unstable loop)")
        d = w["delay_s"]
        delay.append(
            f"{d * 1e3:.3f} ms"
            if math.isfinite(d)
            else f"beyond the scan (> {DELAY_MAX_SAMPLES:g} loop periods)"
        )
    lim_disk = f"≥ {spec.disk_margin_min:g}" if spec.disk_margin_min > 0 else "(none)"
    lim_delay = (
        f"≥ {spec.delay_margin_s_min * 1e3:g} ms ({_periods(spec.delay_margin_s_min / dt)})"
        if spec.delay_margin_s_min > 0
        else "(none)"
    )
    return [
        f"| disk margin (balanced) | {lim_disk} | " + " | ".join(disk) + " |",
        f"| delay margin | {lim_delay} | " + " | ".join(delay) + " |",
    ]


def spec_report(
    cfg: TuneConfig,
    results: dict[str, SpecTuneResult],
    table: dict[str, Any],
    shipment: Shipment,
    *,
    chosen: str | None,
    n_holdout: int,
    n_pool: int,
    elapsed: float,
) -> str:
    """``report.md`` of the spec job: the lead table (or why nothing ships), the study, each
    family's tuning and exchange (``chosen``: the family that met the spec fastest), which
    gains ship and the loop that runs."""
    lines = [f"# cltune tune report (specification, {cfg.aggregate} settling time)", ""]
    if shipment.name:
        lines += [lead_table(cfg, table, f"tuned ({shipment.name})"), "", _use_line(shipment)]
    elif chosen is None:
        lines += [FAILED_NOTE, "", *_no_gains_lines(results), *_limit_lines(cfg, results, table)]
    else:
        lines += [FAILED_NOTE, ""]
        lines.append("**No result passes the stability gate. No gains file was written.**")
        lines += _limit_lines(cfg, results, table)
    lines += ["", _spec_study(cfg, n_holdout, n_pool, elapsed), ""]
    lines += [
        "Every number is an exact metric (exact clamp; settled = inside the band and held "
        f"{cfg.specification.settle_hold_s:g} s before the record ends). The optimiser "
        "minimises a target time T with smooth constraints that imply the exact ones "
        "(docs/tuning.md).",
        "",
        "## Families of the CL law",
        "",
    ]
    for fam, r in results.items():
        lines += _family_lines(fam, r, chosen)
    lines += ["", "## Which gains ship", ""]
    lines.append(
        "Gains ship only if they meet the spec on the tuning scenarios and the loop that runs "
        "is stable (spectral radius < 1) for every hold-out scenario and box corner, with alpha "
        "read by the gauge and by the true tip angle" + _margin_rule(cfg) + "."
    )
    lines += [f"- {n}" for n in shipment.notes]
    lines += ["", loop_check_markdown(table), ""]
    if shipment.name or any(f"tuned ({f})" in table for f in results):  # spec_job._figures
        prefix = "" if shipment.name else FAILED_PREFIX
        shown = (
            "gains.json"
            if shipment.written
            else "gains.json and gains.new.json"
            if shipment.name
            else "the best candidate (not shipped)"
        )
        lines += [
            f"Figures: `{prefix}envelope.png` (hold-out, largest step) and "
            f"`{prefix}response_nominal.png` (nominal plant): {shown} against the paper's "
            "hand-tuned gains.",
            "",
        ]
    return "\n".join(lines)


def _use_line(shipment: Shipment) -> str:
    """Which file holds the shipped gains."""
    if shipment.written:
        return f"**use these gains: gains.json** (CL law, friction `{shipment.name}`)."
    return f"gains.json NOT replaced: {shipment.kept}; the new gains are in gains.new.json."


def limit_rows(
    cfg: TuneConfig,
    exact: dict[str, Any] | None,
    gate: dict[str, Any] | None = None,
    margins: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Every limit of the spec with the value ``exact`` reached and the bound, and whether
    it binds by how much (``by`` = value - bound in the limit's unit; > 0: broken).

    ``exact``: an exact summary on the tuning scenarios (:meth:`SpecProblem.exact`: worst
    over the records, ``slowest_decay_per_s``); ``gate``: the candidate's ``loop_check``
    record (hold-out and box corners), when it was checked. Rows: overshoot, peak deflection
    as the gauge reads it and true, settling, the clamp (in the loop: reported, never
    binding), decay on the tuning scenarios (sigma_min) and stability on the loop that
    runs (spectral radius < 1); with margins in the spec, the disk and delay margins on the
    tuning scenarios (``exact["margins"]``) and on the ship check's sets (``margins``, the
    candidate's :func:`tuner.tuning.margin_terms.margin_record`). An empty list without
    ``exact``.
    """
    if exact is None:
        return []
    spec, w = cfg.specification, exact["worst"]
    record_end = cfg.spec.duration - spec.settle_hold_s
    capped = math.isfinite(spec.settling_s_max)
    settle_bound = spec.settling_s_max if capped else record_end

    row = _limit_row
    rows = [
        row("overshoot", w["overshoot_pct"], spec.overshoot_pct_max, "%"),
        row("peak deflection (gauge)", w["peak_alpha_read_deg"], spec.peak_alpha_deg_max, "deg"),
        row("peak deflection (true)", w["peak_tip_deflection_deg"], spec.peak_alpha_deg_max, "deg"),
        row(
            "settling time" if capped else "settling time (minimised; must settle in the record)",
            w["settling_time_s"],
            settle_bound,
            "s",
        ),
    ]
    clamp = row("peak command (clamp)", w["peak_command_V"], cfg.spec.v_max, "V")
    clamp.update(binds=False, kind="clamped at")
    rows.append(clamp)
    if "slowest_decay_per_s" in exact:
        decay = exact["slowest_decay_per_s"]
        rows.append(row("decay, tuning scenarios", decay, cfg.sigma_min, "1/s", upper=False))
        rows[-1]["spectral_radius"] = math.exp(-decay * cfg.loop.dt)
    if gate is not None:
        rho = max(gate["worst_spectral_radius"].values())
        rows.append(row("spectral radius, hold-out + corners", rho, 1.0, ""))
        rows[-1]["kind"] = "<"
        rows[-1]["binds"] = not rho < 1.0
    return rows + _margin_limit_rows(spec, exact.get("margins"), (margins or {}).get("worst"))


def _limit_row(limit: str, value: float, bound: float, unit: str, *, upper: bool = True) -> dict:
    """One row of :func:`limit_rows`: ``by`` = value - bound (upper limits) or bound - value
    (lower limits); > 0 (or NaN: a loop that blew up) binds."""
    by = (value - bound) if upper else (bound - value)
    return {
        "limit": limit,
        "value": value,
        "bound": bound,
        "unit": unit,
        "kind": "<=" if upper else ">=",
        "binds": not (by <= 1e-9),
        "by": by,
    }


def _margin_limit_rows(
    spec: Any, tuning: dict[str, Any] | None, checked: dict[str, Any] | None
) -> list[dict[str, Any]]:
    """The rows of :func:`limit_rows` of the disk and delay margins the spec asks for, on the
    tuning scenarios and on the ship check's sets (worst margins, None: not checked)."""
    rows = []
    for where, worst in (("tuning scenarios", tuning), ("hold-out + corners + search", checked)):
        if not worst:
            continue
        w = recorded_margins({"margins": {"worst": worst}})
        if spec.disk_margin_min > 0:
            rows.append(
                _limit_row(
                    f"disk margin, {where}", w["disk"], spec.disk_margin_min, "", upper=False
                )
            )
        if spec.delay_margin_s_min > 0:
            rows.append(
                _limit_row(
                    f"delay margin, {where}",
                    w["delay_s"] * 1e3,
                    spec.delay_margin_s_min * 1e3,
                    "ms",
                    upper=False,
                )
            )
    return rows


def limits_markdown(rows: list[dict[str, Any]]) -> list[str]:
    """The table of :func:`limit_rows`: limit, bound, value reached, binds by."""
    if not rows:
        return []

    def num(v: float, unit: str) -> str:
        if v == math.inf:
            return "not settled"
        return f"{v:.4g}{unit}" if unit else f"{v:.6f}"  # a spectral radius: 6 decimals

    lines = ["| limit | bound | value reached | binds |", "|---|---|---|---|"]
    for r in rows:
        unit = f" {r['unit']}" if r["unit"] else ""
        if r["kind"] == "clamped at":
            verdict = "no (the loop clamps it)"
        elif r["binds"]:
            verdict = f"**yes, by {num(r['by'], unit)}**" if math.isfinite(r["by"]) else "**yes**"
        else:
            verdict = f"no (margin {num(-r['by'], unit)})"
        value = num(r["value"], unit)
        if "spectral_radius" in r:
            value += f" (spectral radius {r['spectral_radius']:.6f})"
        lines.append(f"| {r['limit']} | {r['kind']} {r['bound']:g}{unit} | {value} | {verdict} |")
    return lines


def _no_gains_lines(results: dict[str, SpecTuneResult]) -> list[str]:
    """Why no gains meet the spec: each family's diagnosis."""
    lines = [
        "**The tuner found no gains that meet the specification. No gains file was "
        "written.** For each limit, the best value the tuner reached with the others "
        "held (SLSQP is a local solver: these are the values it reached, not proven "
        "limits):",
        "",
    ]
    return lines + [f"- {fam}: {d}" for fam, r in results.items() for d in r.diagnosis]


def family_limits(
    cfg: TuneConfig, fam: str, r: SpecTuneResult, table: dict[str, Any]
) -> list[dict[str, Any]]:
    """:func:`limit_rows` of one family's result: its best candidate (else its closest
    start) on its tuning scenarios, and its check on the loop that runs when it had one."""
    entry = table.get(f"tuned ({fam})", {})
    return limit_rows(cfg, r.evidence, entry.get("loop_check"), entry.get("margins"))


def binding_summary(rows: list[dict[str, Any]]) -> str:
    """The binding limits of :func:`limit_rows` in one line ('' when none binds)."""
    return "; ".join(
        f"{r['limit']} "
        + (f"{r['value']:.4g} {r['unit']}" if r["unit"] else f"{r['value']:.6f}")
        + f" (bound {r['kind']} {r['bound']:g})"
        for r in rows
        if r["binds"]
    )


def _limit_lines(
    cfg: TuneConfig, results: dict[str, SpecTuneResult], table: dict[str, Any]
) -> list[str]:
    """Each family's limit table (:func:`limit_rows`) for a failed run's report."""
    lines: list[str] = []
    for fam, r in results.items():
        rows = family_limits(cfg, fam, r, table)
        if not rows:
            lines += ["", f"- {fam}: no start to evaluate"]
            continue
        what = (
            "its best candidate"
            if r.best is not None
            else "its start nearest to stable (no start is stable on every tuning scenario)"
        )
        lines += [
            "",
            f"Every limit, **{fam}** family: {what}, worst over its "
            f"{len(r.problem.scenarios)} tuning scenarios at every step (the spectral radius: "
            "hold-out and box corners, both readings):",
            "",
            *limits_markdown(rows),
        ]
    return lines


def _spec_study(cfg: TuneConfig, n_holdout: int, n_pool: int, elapsed: float) -> str:
    """The spec report's paragraph on the loop, the steps and the scenario sets."""
    spec = cfg.specification
    return (
        f"Tuned and checked on the **{cfg.loop.label}**; steps "
        f"{', '.join(f'{s:g}' for s in spec.steps_deg)} deg, clamp ±{cfg.spec.v_max:g} V, "
        f"records {cfg.spec.duration:g} s (the optimiser's {spec.horizon_s:g} s). Tuning set: "
        f"{cfg.scenarios} samples (seed {cfg.seed}) plus the pool scenarios exchanged in; "
        f"exchange pool {n_pool} (seed {cfg.exchange_seed}); hold-out {n_holdout} fresh "
        f"samples (seed {cfg.holdout_seed}), never used in tuning; high fidelity: "
        f"{HIFI_MODES}-mode loop with quantised sensors and noise, nominal + "
        f"{cfg.hifi_samples} samples. Total time {elapsed:.1f} s."
    )


def _family_lines(fam: str, r: SpecTuneResult, chosen: str | None) -> list[str]:
    """One family of the CL law: its result, the pool check, the solves and the exchange."""
    b = r.best
    if b is None:
        return [f"- **{fam}**: no stable start"]
    g = ", ".join(f"{k}={v:.6g}" for k, v in b.gains.to_dict().items()) if b.gains else "-"
    pool = r.pool
    ptxt = (
        f"; pool worst settling {pool['worst']['settling_time_s']:.3f} s, spec "
        f"{'met' if pool['met'] else 'NOT met: ' + '; '.join(pool['violations'])}"
        if pool
        else ""
    )
    head = (
        f"- **{fam}**{' (chosen)' if fam == chosen else ''}: spec "
        f"{'met' if b.met else 'NOT met'} on {len(r.problem.scenarios)} tuning scenarios, "
        f"exact worst settling {b.worst_settling_s:.3f} s{ptxt}; {len(r.solves)} solves, "
        f"{sum(s.iterations for s in r.solves)} SLSQP iterations, {r.time_s:.1f} s; "
        f"gains {g}; K = [{', '.join(f'{k:.5g}' for k in b.K)}]"
    )
    return [head] + [f"  - exchange {e}" for e in r.exchange]


def _settled(summary: dict[str, Any]) -> str:
    """The settled share of a summary, rounded down (100.0% only when every record settles)."""
    n = summary.get("records", summary.get("count", 0))
    return format_yield(round(summary["settled_fraction"] * n), n)
