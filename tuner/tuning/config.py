"""The configuration of a tuning study: the embedded default, a TOML file, CLI overrides.

:func:`load_tune_config` merges the three documents (:func:`merged_document`) and hands each
table to its own parser (``_tune_fields``, ``experiment_spec``, ``_spec_fields``, ...);
every parser names the ``table.key`` it refuses, in the words of :mod:`plant.validation`.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from plant._io import read_toml
from plant.errors import ConfigError, GainsError
from plant.parameters import FlexibleLinkParams, voltage_limit
from plant.resources import require_memory
from plant.uncertainty import SAMPLERS, UncertaintyBox
from plant.validation import (
    choice,
    did_you_mean,
    is_real,
    is_whole,
    positive,
    probability,
    real,
    whole,
)
from tuner.control.cl_gains import CLGains, positivity_violations
from tuner.control.linear_law import FRICTION_MODES
from tuner.sim.closed_loop import SimulationSpec
from tuner.sim.sampled_loop import LoopModel
from tuner.tuning.defaults import default_config_document
from tuner.tuning.objective import ObjectiveWeights
from tuner.tuning.specification import Specification

__all__ = [
    "AGGREGATES",
    "IPOPT_KEYS_SET_ELSEWHERE",
    "MODES",
    "TUNE_BYTES_PER_RECORD_SAMPLE",
    "WEIGHTED_ON_DESIGN",
    "TuneConfig",
    "experiment_spec",
    "load_tune_config",
    "merged_document",
    "montecarlo_settings",
]

MODES: tuple[str, ...] = ("all", "epsilon,c0")
AGGREGATES: tuple[str, ...] = ("mean", "worst", "cvar")
VOLTAGE_MODES: tuple[str, ...] = ("clamp", "no_saturation")
LOOP_MODELS: tuple[str, ...] = ("sampled", "design")
OBJECTIVES: tuple[str, ...] = ("spec", "weighted")
WEIGHTED_ON_DESIGN = (
    "tune.objective: 'weighted' with loop.model = 'sampled' is not a tuning path: the weighted "
    "objective tunes the design model (loop.model = 'design'); the sampled loop is tuned by "
    "objective = 'spec'"
)
"""Why a study asking for the weighted objective on the sampled loop is refused."""
HESSIANS: tuple[str, ...] = ("limited-memory", "exact")
JIT_MODES: tuple[str, ...] = ("auto", "on", "off")
TABLES: tuple[str, ...] = (
    "tune",
    "spec",
    "loop",
    "experiment",
    "objective",
    "start",
    "bounds",
    "montecarlo",
    "uncertainty",
    "parameters",
)
CLOSED_TABLES: tuple[str, ...] = TABLES[:8]
"""Tables whose keys are fixed by the default (an unknown key is refused)."""
IPOPT_TABLE = "ipopt"
"""The sub-table ``[tune.ipopt]``: options handed to IPOPT as they are."""
IPOPT_KEYS_SET_ELSEWHERE: dict[str, str] = {
    "max_iter": "tune.max_iter",
    "hessian_approximation": "tune.hessian",
}
"""IPOPT options that the study sets through its own keys (refused in ``[tune.ipopt]``)."""
EXPERIMENT_FIELDS: dict[str, str] = {
    "theta_d": "step_deg",
    "duration": "duration_s",
    "dt": "dt_s",
    "v_max": "voltage_limit_V",
}
"""SimulationSpec attribute -> its key in ``[experiment]`` (for the messages)."""


# --------------------------------------------------------------------------- merging
def _merge(base: dict[str, Any], over: dict[str, Any], where: str) -> dict[str, Any]:
    """``base`` overlaid by ``over`` table by table (``where`` names ``over`` in messages).

    A given ``[uncertainty]`` replaces the default box; ``[tune.ipopt]`` is merged option by
    option (any name: IPOPT judges them); the other closed tables refuse unknown keys."""
    out = copy.deepcopy(base)
    for table, values in over.items():
        if table not in TABLES:
            hint = did_you_mean([table], TABLES) or ";"
            raise ConfigError(f"{where}: unknown table [{table}]{hint} known: {', '.join(TABLES)}")
        if not isinstance(values, dict):
            raise ConfigError(f"{where}: [{table}] must be a table")
        if table == "uncertainty" and values:
            out[table] = copy.deepcopy(values)  # a box given replaces the default box
            continue
        known = set(base.get(table, {}))
        if table == "montecarlo" and "spec" in values:
            raise ConfigError(
                f"{where}: [montecarlo] spec: the Monte Carlo yield is judged by the [spec] table "
                "(overshoot_pct_max, peak_alpha_deg_max, settling_s_max, ...); move the limits "
                "there"
            )
        if table in CLOSED_TABLES:
            unknown = sorted(set(values) - known)
            if unknown:
                hint = did_you_mean(unknown, sorted(known)) or ";"
                raise ConfigError(
                    f"{where}: unknown key(s) in [{table}]: {', '.join(unknown)}{hint} "
                    f"known: {', '.join(sorted(known))}"
                )
        values = copy.deepcopy(values)
        if table == "tune" and IPOPT_TABLE in values:
            values[IPOPT_TABLE] = _merge_ipopt(out["tune"].get(IPOPT_TABLE, {}), values, where)
        out.setdefault(table, {}).update(values)
    return out


def _merge_ipopt(base: dict[str, Any], tune: dict[str, Any], where: str) -> dict[str, Any]:
    """The default ``[tune.ipopt]`` options overlaid by the ones ``tune`` gives."""
    given = tune[IPOPT_TABLE]
    if not isinstance(given, dict):
        raise ConfigError(f"{where}: [tune.{IPOPT_TABLE}] must be a table of IPOPT options")
    return {**base, **given}


def merged_document(
    path: str | Path | None = None,
    *,
    overrides: dict[str, dict[str, Any]] | None = None,
    extra_tables: tuple[str, ...] = (),
    document: dict[str, Any] | None = None,
    where: str = "config",
) -> dict[str, Any]:
    """The default study overlaid by the file ``path`` (or ``document``), then by
    ``overrides`` (arguments as :func:`load_tune_config`); not validated beyond the keys."""
    doc = default_config_document()
    if path is not None and document is not None:
        raise ConfigError("config: give a file or a document, not both")
    if path is not None:
        path = Path(path)
        document, where = read_toml(path, "config file"), str(path)
    if document is not None:
        doc = _merge(doc, {k: v for k, v in document.items() if k not in extra_tables}, where)
    if overrides:
        doc = _merge(doc, overrides, "command line")
    return doc


# --------------------------------------------------------------------------- the tables
def _positive_or_inf(field: str, value: Any) -> float:
    """``inf`` (no limit) or a finite number > 0."""
    if is_real(value) and value == math.inf:
        return math.inf
    return positive(field, value)


def _ipopt_options(values: Any) -> dict[str, str | int | float]:
    """``[tune.ipopt]``: option name -> a string, a whole number or a finite real (IPOPT
    refuses names and values it does not know when the solver is built)."""
    if not isinstance(values, dict):
        raise ConfigError(f"tune.{IPOPT_TABLE}: must be a table of IPOPT options, got {values!r}")
    out: dict[str, str | int | float] = {}
    for name, value in values.items():
        field = f"tune.{IPOPT_TABLE}.{name}"
        if name in IPOPT_KEYS_SET_ELSEWHERE:
            raise ConfigError(f"{field}: set by {IPOPT_KEYS_SET_ELSEWHERE[name]}, not here")
        if isinstance(value, str):
            out[name] = value
        elif is_whole(value):
            out[name] = int(value)
        elif is_real(value):
            out[name] = real(field, value)
        else:
            raise ConfigError(
                f"{field}: expected a string, a whole number or a real number, got {value!r}"
            )
    return out


def _tune_fields(t: dict[str, Any]) -> dict[str, Any]:
    """The ``[tune]`` table (``margin`` is read with ``[start]``)."""
    corners = t["corners"]
    if not isinstance(corners, bool):
        raise ConfigError(f"tune.corners: expected true or false, got {corners!r}")
    return {
        "objective": choice("tune.objective", t["objective"], OBJECTIVES),
        "mode": choice("tune.mode", t["mode"], MODES),
        "aggregate": choice("tune.aggregate", t["aggregate"], AGGREGATES),
        "cvar_beta": real("tune.cvar_beta", t["cvar_beta"], lo=0.0, hi=1.0, hi_open=True),
        "scenarios": whole("tune.scenarios", t["scenarios"], lo=1),
        "sampler": choice("tune.sampler", t["sampler"], SAMPLERS),
        "corners": corners,
        "seed": whole("tune.seed", t["seed"], lo=0),
        "holdout_samples": whole("tune.holdout_samples", t["holdout_samples"], lo=0),
        "holdout_seed": whole("tune.holdout_seed", t["holdout_seed"], lo=0),
        "multistart": whole("tune.multistart", t["multistart"], lo=0),
        "sigma_min": real("tune.sigma_min", t["sigma_min"], lo=0.0),
        "pole_speed_max": _positive_or_inf("tune.pole_speed_max", t["pole_speed_max"]),
        "voltage": choice("tune.voltage", t["voltage"], VOLTAGE_MODES),
        "smoothness": positive("tune.smoothness", t["smoothness"]),
        "friction": choice("tune.friction", t["friction"], FRICTION_MODES),
        "max_iter": whole("tune.max_iter", t["max_iter"], lo=1),
        "hessian": choice("tune.hessian", t["hessian"], HESSIANS),
        "jit": choice("tune.jit", t["jit"], JIT_MODES),
        "ipopt": _ipopt_options(t.get(IPOPT_TABLE, {})),
    }


def experiment_spec(exp: dict[str, Any]) -> SimulationSpec:
    """The ``[experiment]`` table (``step_deg``, ``duration_s``, ``dt_s``, ``voltage_limit_V``,
    a clamp in (0, 24] V: :func:`plant.parameters.voltage_limit`); SimulationSpec's own
    refusals are renamed to its keys."""
    try:
        return SimulationSpec(
            theta_d=math.radians(real("experiment.step_deg", exp["step_deg"])),
            duration=real("experiment.duration_s", exp["duration_s"]),
            dt=real("experiment.dt_s", exp["dt_s"]),
            v_max=voltage_limit("experiment.voltage_limit_V", exp["voltage_limit_V"]),
        )
    except ConfigError as exc:
        msg = str(exc)
        if not msg.startswith("experiment."):
            field, _, rule = msg.partition(": ")
            msg = f"experiment.{EXPERIMENT_FIELDS.get(field, field)}: {rule}"
        raise ConfigError(msg) from None


def _families(raw: Any) -> tuple[str, ...]:
    """``spec.families``: a non-empty list of distinct friction modes."""
    if isinstance(raw, str) or not isinstance(raw, list) or not raw:
        raise ConfigError(
            f"spec.families: expected a list of friction modes ({', '.join(FRICTION_MODES)}), "
            f"got {raw!r}"
        )
    families = tuple(choice("spec.families", f, FRICTION_MODES) for f in raw)
    if len(set(families)) != len(families):
        raise ConfigError(f"spec.families: each friction mode at most once, got {raw!r}")
    return families


def _spec_fields(table: dict[str, Any]) -> dict[str, Any]:
    """The ``[spec]`` table: the Specification and the spec job's own keys."""
    sp = dict(table)
    fields = {
        "families": _families(sp.pop("families")),
        "exchange_samples": whole("spec.exchange_samples", sp.pop("exchange_samples"), lo=0),
        "exchange_seed": whole("spec.exchange_seed", sp.pop("exchange_seed"), lo=0),
        "hifi_samples": whole("spec.hifi_samples", sp.pop("hifi_samples"), lo=0),
    }
    fields["specification"] = Specification.from_dict(sp, "spec")
    return fields


def _loop_fields(table: dict[str, Any]) -> dict[str, Any]:
    """The ``[loop]`` table: which model, and the sampled loop's settings."""
    lp = dict(table)
    model = choice("loop.model", lp.pop("model"), LOOP_MODELS)
    try:
        return {"loop_model": model, "loop": LoopModel(**lp)}
    except TypeError as exc:
        raise ConfigError(f"loop: {exc}") from None


def _objective_weights(table: dict[str, Any]) -> ObjectiveWeights:
    """The ``[objective]`` table."""
    try:
        return ObjectiveWeights(**table)
    except TypeError as exc:
        raise ConfigError(f"objective: {exc}") from None


def _bounds(doc: dict[str, Any], name: str) -> tuple[float, float]:
    """``bounds.<name>``: [min, max], finite, min < max (and min > 0 for epsilon, c0)."""
    b = doc["bounds"][name]
    if not isinstance(b, list) or len(b) != 2 or not all(is_real(v) for v in b):
        raise ConfigError(f"bounds.{name}: expected [min, max], got {b!r}")
    lo, hi = float(b[0]), float(b[1])
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConfigError(f"bounds.{name}: must be finite with min < max, got [{lo}, {hi}]")
    if name in ("epsilon", "c0") and lo <= 0:
        raise ConfigError(f"bounds.{name}: min must be > 0, got {lo}")
    return lo, hi


def _gain_fields(doc: dict[str, Any]) -> dict[str, Any]:
    """``[start]``, ``tune.margin`` and ``[bounds]``: start gains that keep (40) with the
    margin and lie inside the bounds."""
    try:
        start = CLGains(**doc["start"])
    except GainsError as exc:
        raise GainsError(f"start: {exc}") from None
    except (ConfigError, TypeError) as exc:
        raise ConfigError(f"start.{exc}") from None
    margin = real("tune.margin", doc["tune"]["margin"], lo=0.0)
    bad = positivity_violations(*start.to_vector(), margin=margin)
    if bad:
        raise GainsError(
            f"start: the start gains break (40) with margin {margin:g}: " + "; ".join(bad)
        )
    bounds = {name: _bounds(doc, name) for name in ("epsilon", "c0", "a2", "a3")}
    for name in ("epsilon", "c0"):
        lo, hi = bounds[name]
        v = getattr(start, name)
        if not lo <= v <= hi:
            raise ConfigError(f"start.{name}: {v:g} lies outside bounds.{name} [{lo:g}, {hi:g}]")
    return {"start": start, "margin": margin, "bounds": bounds}


def _plant_fields(doc: dict[str, Any], params_file: str | Path | None) -> dict[str, Any]:
    """``[parameters]`` (or the parameters file) and ``[uncertainty]``."""
    nominal = (
        FlexibleLinkParams.from_toml(params_file)
        if params_file is not None
        else FlexibleLinkParams.from_mapping(doc.get("parameters", {}), where="parameters")
    )
    return {"nominal": nominal, "box": UncertaintyBox.from_spec(doc["uncertainty"], nominal)}


def _check_consistency(cfg: TuneConfig) -> None:
    """The rules that tie tables together (pole region, one tuning path per model: spec on
    the sampled loop, weighted on the design model; fresh seeds)."""
    if cfg.pole_speed_max <= cfg.sigma_min:
        raise ConfigError(
            f"tune.pole_speed_max: must exceed tune.sigma_min ({cfg.sigma_min:g}), "
            f"got {cfg.pole_speed_max:g}"
        )
    if cfg.objective == "spec":
        if cfg.aggregate == "mean":
            raise ConfigError(
                "tune.aggregate: the spec objective minimises the worst or the CVaR settling "
                "time ('worst' or 'cvar'), got 'mean'"
            )
        if cfg.loop_model != "sampled":
            raise ConfigError(
                "tune.objective: 'spec' tunes on the sampled loop (loop.model = 'sampled'); "
                "the design model takes objective = 'weighted'"
            )
        if cfg.exchange_samples and cfg.exchange_seed in (cfg.seed, cfg.holdout_seed):
            raise ConfigError(
                "spec.exchange_seed: must differ from tune.seed and tune.holdout_seed (the "
                "exchange pool must be fresh samples)"
            )
    if cfg.objective == "weighted" and cfg.loop_model != "design":
        raise ConfigError(WEIGHTED_ON_DESIGN)
    if cfg.holdout_samples and cfg.holdout_seed == cfg.seed:
        raise ConfigError(
            "tune.holdout_seed: must differ from tune.seed (a hold-out set must be fresh samples)"
        )


TUNE_BYTES_PER_RECORD_SAMPLE = 256
"""Memory of a tune per tuning scenario, per step size and per sample of its records [bytes].

Measured once as the peak RSS of ``cltune tune`` (default spec objective, sampled loop,
both families, narrow box, 8 hold-out and 8 pool samples, multistart 0, max_iter 3) at
tune.scenarios = 4, 16, 48: 255, 267 and 336 MiB, a slope of 1.84 MiB per scenario (it
grows with the scenarios: the optimiser's records and sensitivities, 20 rows per sample,
and the exact checks' records); over 2 step sizes x 4001 samples (4 s at 1 kHz, the longer
of spec.horizon_s and experiment.duration_s) that is 241 bytes, rounded up to 256.
"""


def _check_memory(cfg: TuneConfig) -> None:
    """Refuse a study whose tuning scenarios' records cannot fit in memory (before sampling)."""
    n = cfg.scenarios + (2**cfg.box.dimension if cfg.corners else 0)
    record_s = max(cfg.specification.horizon_s, cfg.spec.duration)
    step = 1.0 / cfg.loop.rate_hz if cfg.loop_model == "sampled" else cfg.spec.dt
    samples = record_s / step + 1
    records = n * len(cfg.specification.steps_deg)
    require_memory(
        "tune.scenarios",
        float(records) * samples * TUNE_BYTES_PER_RECORD_SAMPLE,
        f"{n} tuning scenarios x {len(cfg.specification.steps_deg)} steps of {samples:.0f} samples",
    )


# --------------------------------------------------------------------------- the config
@dataclass(frozen=True, kw_only=True)
class TuneConfig:
    """A validated tuning study (see ``tuner/tuning/default_study.toml`` for every field's meaning).

    Build with :func:`load_tune_config`; ``document`` is the merged TOML for provenance;
    ``ipopt`` holds the ``[tune.ipopt]`` options (name -> value, without the prefix).
    """

    objective: str
    mode: str
    aggregate: str
    cvar_beta: float
    scenarios: int
    sampler: str
    corners: bool
    seed: int
    holdout_samples: int
    holdout_seed: int
    multistart: int
    margin: float
    sigma_min: float
    pole_speed_max: float
    voltage: str
    smoothness: float
    friction: str
    max_iter: int
    hessian: str
    jit: str
    ipopt: dict[str, str | int | float]
    spec: SimulationSpec
    specification: Specification
    families: tuple[str, ...]
    exchange_samples: int
    exchange_seed: int
    hifi_samples: int
    loop_model: str
    loop: LoopModel
    weights: ObjectiveWeights
    start: CLGains
    bounds: dict[str, tuple[float, float]]
    box: UncertaintyBox
    nominal: FlexibleLinkParams
    document: dict[str, Any]

    def scenario_sets(self) -> dict[str, list]:
        """The study's scenario sets, each from its own seed: ``tuning`` (``scenarios``
        samples, plus the corners with ``corners = true``), ``pool`` (the spec objective's
        exchange pool), ``holdout`` (fresh samples, never tuned on) and ``corners`` (all
        2^d vertices of the box). Empty lists where the study asks for none."""
        box, method = self.box, self.sampler

        def fresh(n: int, seed: int) -> list:
            return box.sample_scenarios(n, seed=seed, method=method) if n else []

        return {
            "tuning": box.sample_scenarios(
                self.scenarios, seed=self.seed, method=method, corners=self.corners
            ),
            "pool": fresh(self.exchange_samples, self.exchange_seed),
            "holdout": fresh(self.holdout_samples, self.holdout_seed),
            "corners": box.vertex_scenarios(),
        }

    @property
    def smooth_spec(self) -> SimulationSpec:
        """The experiment with the smooth clamp, as the optimiser sees it."""
        return SimulationSpec(
            theta_d=self.spec.theta_d,
            duration=self.spec.duration,
            dt=self.spec.dt,
            v_max=self.spec.v_max,
            clamp="smooth",
            smoothness=self.smoothness,
        )


def montecarlo_settings(table: dict[str, Any], where: str = "montecarlo") -> dict[str, Any]:
    """The checked ``[montecarlo]`` table of a merged config: ``samples`` (a whole number >= 1),
    ``seed`` (>= 0) and ``confidence`` (in (0, 1)) of ``cltune validate`` and the robustness
    study; the spec they judge is the ``[spec]`` table (or the gains file's)."""
    return {
        "samples": whole(f"{where}.samples", table["samples"], lo=1),
        "seed": whole(f"{where}.seed", table["seed"], lo=0),
        "confidence": probability(f"{where}.confidence", table["confidence"]),
    }


def load_tune_config(
    path: str | Path | None = None,
    *,
    overrides: dict[str, dict[str, Any]] | None = None,
    params_file: str | Path | None = None,
    extra_tables: tuple[str, ...] = (),
    document: dict[str, Any] | None = None,
    where: str = "config",
) -> TuneConfig:
    """The default study, overlaid by the TOML file ``path`` and then by ``overrides``.

    Parameters
    ----------
    path : str or Path, optional
        A study TOML (same layout as the default).
    overrides : dict, optional
        Table -> key -> value, applied last (the command line's flags).
    params_file : str or Path, optional
        A parameters TOML that replaces ``[parameters]`` as the nominal plant.
    extra_tables : tuple of str
        Tables of the file (or ``document``) that belong to the caller (e.g. ``pareto``,
        ``study``): skipped here instead of refused as unknown; the caller validates them.
    document : dict, optional
        An already parsed config (e.g. a study's ``config.toml``), merged like a file and
        named ``where`` in messages. Not together with ``path``.
    where : str
        How messages name ``document``.

    Raises
    ------
    ConfigError
        Naming the table.key and the rule for any invalid entry.
    GainsError
        Start gains that break (40).
    """
    doc = merged_document(
        path, overrides=overrides, extra_tables=extra_tables, document=document, where=where
    )
    spec = experiment_spec(doc["experiment"])
    montecarlo_settings(doc["montecarlo"])  # refused now, used by the analyses
    spec_fields = _spec_fields(doc["spec"])
    loop_fields = _loop_fields(doc["loop"])
    weights = _objective_weights(doc["objective"])
    gain_fields = _gain_fields(doc)
    plant_fields = _plant_fields(doc, params_file)
    cfg = TuneConfig(
        **_tune_fields(doc["tune"]),
        **spec_fields,
        **loop_fields,
        **gain_fields,
        **plant_fields,
        spec=spec,
        weights=weights,
        document=doc,
    )
    _check_consistency(cfg)
    _check_memory(cfg)
    return cfg
