"""The configuration of a tuning study: the embedded default, a TOML file, CLI overrides."""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from plant.errors import ConfigError, GainsError
from plant.parameters import FlexibleLinkParams
from plant.uncertainty import SAMPLERS, UncertaintyBox
from plant.validation import whole
from tuner.control.cl_gains import CLGains
from tuner.control.linear_law import FRICTION_MODES
from tuner.sim.closed_loop import SimulationSpec
from tuner.sim.sampled_loop import LoopModel
from tuner.tuning.objective import ObjectiveWeights
from tuner.tuning.specification import Specification

__all__ = ["AGGREGATES", "MODES", "TuneConfig", "default_config_document", "load_tune_config"]

MODES: tuple[str, ...] = ("all", "epsilon,c0")
AGGREGATES: tuple[str, ...] = ("mean", "worst", "cvar")
VOLTAGE_MODES: tuple[str, ...] = ("clamp", "no_saturation")
LOOP_MODELS: tuple[str, ...] = ("sampled", "design")
OBJECTIVES: tuple[str, ...] = ("spec", "weighted")
TABLES: tuple[str, ...] = (
    "tune",
    "spec",
    "loop",
    "experiment",
    "objective",
    "start",
    "bounds",
    "uncertainty",
    "parameters",
)


def default_config_document() -> dict[str, Any]:
    """The embedded default study (``tuner/tuning/default_study.toml``) as a dict."""
    text = (
        resources.files("tuner.tuning").joinpath("default_study.toml").read_text(encoding="utf-8")
    )
    return tomllib.loads(text)


def _merge(base: dict[str, Any], over: dict[str, Any], where: str) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for table, values in over.items():
        if table not in TABLES:
            raise ConfigError(f"{where}: unknown table [{table}]; known: {', '.join(TABLES)}")
        if not isinstance(values, dict):
            raise ConfigError(f"{where}: [{table}] must be a table")
        if table == "uncertainty" and values:
            out[table] = copy.deepcopy(values)  # a box given replaces the default box
            continue
        known = set(base.get(table, {}))
        if table in ("tune", "spec", "loop", "experiment", "objective", "start", "bounds"):
            unknown = sorted(set(values) - known)
            if unknown:
                raise ConfigError(
                    f"{where}: unknown key(s) in [{table}]: {', '.join(unknown)}; "
                    f"known: {', '.join(sorted(known))}"
                )
        out.setdefault(table, {}).update(copy.deepcopy(values))
    return out


def _bounds(doc: dict[str, Any], name: str) -> tuple[float, float]:
    b = doc["bounds"][name]
    if (
        not isinstance(b, list)
        or len(b) != 2
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in b)
    ):
        raise ConfigError(f"bounds.{name}: expected [min, max], got {b!r}")
    lo, hi = float(b[0]), float(b[1])
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConfigError(f"bounds.{name}: must be finite with min < max, got [{lo}, {hi}]")
    if name in ("epsilon", "c0") and lo <= 0:
        raise ConfigError(f"bounds.{name}: min must be > 0, got {lo}")
    return lo, hi


def _choice(value: Any, choices: tuple[str, ...], where: str) -> str:
    if value not in choices:
        raise ConfigError(f"{where}: expected one of {', '.join(choices)}, got {value!r}")
    return value


def _whole(value: Any, where: str, minimum: int) -> int:
    return whole(where, value, lo=minimum)


def _number(
    value: Any,
    where: str,
    *,
    lo: float | None = None,
    lo_open: bool = False,
    hi: float | None = None,
    hi_open: bool = False,
) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where}: expected a finite number, got {value!r}")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise ConfigError(f"{where}: must be {'>' if lo_open else '>='} {lo:g}, got {value!r}")
    if hi is not None and (value >= hi if hi_open else value > hi):
        raise ConfigError(f"{where}: must be {'<' if hi_open else '<='} {hi:g}, got {value!r}")
    return float(value)


def _speed(value: Any) -> float:
    if isinstance(value, float) and value == math.inf:
        return value
    return _number(value, "tune.pole_speed_max", lo=0.0, lo_open=True)


@dataclass(frozen=True, kw_only=True)
class TuneConfig:
    """A validated tuning study (see ``tuner/tuning/default_study.toml`` for every field's meaning).

    Build with :func:`load_tune_config`; ``document`` is the merged TOML for provenance.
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
    extra_tables : tuple of str
        Tables of the file (or ``document``) that belong to the caller (e.g. ``pareto``,
        ``study``): skipped here instead of refused as unknown; the caller validates them.
    document : dict, optional
        An already parsed config (e.g. a study's ``config.toml``), merged like a file and
        named ``where`` in messages. Not together with ``path``.

    Raises
    ------
    ConfigError
        Naming the table.key and the rule for any invalid entry.
    """
    doc = default_config_document()
    if path is not None and document is not None:
        raise ConfigError("config: give a file or a document, not both")
    if path is not None:
        path = Path(path)
        try:
            user = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: not valid TOML ({exc})") from None
        user = {k: v for k, v in user.items() if k not in extra_tables}
        doc = _merge(doc, user, str(path))
    if document is not None:
        doc = _merge(doc, {k: v for k, v in document.items() if k not in extra_tables}, where)
    if overrides:
        doc = _merge(doc, overrides, "command line")

    t = doc["tune"]
    exp = doc["experiment"]
    spec_keys = {
        "theta_d": "step_deg",
        "duration": "duration_s",
        "dt": "dt_s",
        "v_max": "voltage_limit_V",
    }
    try:
        spec = SimulationSpec(
            theta_d=math.radians(_number(exp["step_deg"], "experiment.step_deg")),
            duration=_number(exp["duration_s"], "experiment.duration_s"),
            dt=_number(exp["dt_s"], "experiment.dt_s"),
            v_max=_number(exp["voltage_limit_V"], "experiment.voltage_limit_V"),
        )
    except ConfigError as exc:
        msg = str(exc)
        if not msg.startswith("experiment."):
            field, _, rule = msg.partition(": ")
            msg = f"experiment.{spec_keys.get(field, field)}: {rule}"
        raise ConfigError(msg) from None
    sp = dict(doc["spec"])
    families_raw = sp.pop("families")
    if isinstance(families_raw, str) or not isinstance(families_raw, list) or not families_raw:
        raise ConfigError(
            f"spec.families: expected a list of friction modes ({', '.join(FRICTION_MODES)}), "
            f"got {families_raw!r}"
        )
    families = tuple(_choice(f, FRICTION_MODES, "spec.families") for f in families_raw)
    if len(set(families)) != len(families):
        raise ConfigError(f"spec.families: each friction mode at most once, got {families_raw!r}")
    exchange_samples = _whole(sp.pop("exchange_samples"), "spec.exchange_samples", 0)
    exchange_seed = _whole(sp.pop("exchange_seed"), "spec.exchange_seed", 0)
    hifi_samples = _whole(sp.pop("hifi_samples"), "spec.hifi_samples", 0)
    try:
        specification = Specification(**sp)
    except ConfigError as exc:
        raise ConfigError(f"spec.{exc}") from None
    lp = dict(doc["loop"])
    loop_model = _choice(lp.pop("model"), LOOP_MODELS, "loop.model")
    try:
        loop = LoopModel(**lp)
    except TypeError as exc:
        raise ConfigError(f"loop: {exc}") from None
    obj = dict(doc["objective"])
    try:
        weights = ObjectiveWeights(**obj)
    except TypeError as exc:
        raise ConfigError(f"objective: {exc}") from None
    try:
        start = CLGains(**doc["start"])
    except GainsError as exc:
        raise GainsError(f"start: {exc}") from None
    except (ConfigError, TypeError) as exc:
        raise ConfigError(f"start.{exc}") from None
    margin = _number(t["margin"], "tune.margin", lo=0.0)
    from tuner.control.cl_gains import positivity_violations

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
    nominal = (
        FlexibleLinkParams.from_toml(params_file)
        if params_file is not None
        else FlexibleLinkParams.from_mapping(doc.get("parameters", {}), where="parameters")
    )
    box = UncertaintyBox.from_spec(doc["uncertainty"], nominal)
    corners = t["corners"]
    if not isinstance(corners, bool):
        raise ConfigError(f"tune.corners: expected true or false, got {corners!r}")
    cfg = TuneConfig(
        objective=_choice(t["objective"], OBJECTIVES, "tune.objective"),
        mode=_choice(t["mode"], MODES, "tune.mode"),
        aggregate=_choice(t["aggregate"], AGGREGATES, "tune.aggregate"),
        cvar_beta=_number(t["cvar_beta"], "tune.cvar_beta", lo=0.0, hi=1.0, hi_open=True),
        scenarios=_whole(t["scenarios"], "tune.scenarios", 1),
        sampler=_choice(t["sampler"], SAMPLERS, "tune.sampler"),
        corners=corners,
        seed=_whole(t["seed"], "tune.seed", 0),
        holdout_samples=_whole(t["holdout_samples"], "tune.holdout_samples", 0),
        holdout_seed=_whole(t["holdout_seed"], "tune.holdout_seed", 0),
        multistart=_whole(t["multistart"], "tune.multistart", 0),
        margin=margin,
        sigma_min=_number(t["sigma_min"], "tune.sigma_min", lo=0.0),
        pole_speed_max=_speed(t["pole_speed_max"]),
        voltage=_choice(t["voltage"], VOLTAGE_MODES, "tune.voltage"),
        smoothness=_number(t["smoothness"], "tune.smoothness", lo=0.0, lo_open=True),
        friction=_choice(t["friction"], FRICTION_MODES, "tune.friction"),
        max_iter=_whole(t["max_iter"], "tune.max_iter", 1),
        hessian=_choice(t["hessian"], ("limited-memory", "exact"), "tune.hessian"),
        jit=_choice(t["jit"], ("auto", "on", "off"), "tune.jit"),
        spec=spec,
        specification=specification,
        families=families,
        exchange_samples=exchange_samples,
        exchange_seed=exchange_seed,
        hifi_samples=hifi_samples,
        loop_model=loop_model,
        loop=loop,
        weights=weights,
        start=start,
        bounds=bounds,
        box=box,
        nominal=nominal,
        document=doc,
    )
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
    if cfg.holdout_samples and cfg.holdout_seed == cfg.seed:
        raise ConfigError(
            "tune.holdout_seed: must differ from tune.seed (a hold-out set must be fresh samples)"
        )
    return cfg
