"""Parameter uncertainty: a box around the nominal plant, sampled quasi-randomly.

The controller always uses the nominal parameters; each scenario's plant uses a sample.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import itertools
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import atomic_write_bytes, private_cache_folder, read_bytes
from plant.errors import ConfigError
from plant.parameters import PARAM_NAMES, FlexibleLinkParams
from plant.validation import probability, real, whole

__all__ = [
    "DEFAULT_BOX_SPEC",
    "LOOP_NOMINAL",
    "LOOP_PARAM_NAMES",
    "SAMPLERS",
    "Interval",
    "Scenario",
    "UncertaintyBox",
    "sobol_points",
]

SAMPLERS: tuple[str, ...] = ("sobol", "lhs")

DEFAULT_BOX_SPEC: dict[str, dict[str, Any]] = {
    # Quanser's material gives K_st 1.3..1.66 and a 0.381 m link: the lower bounds reach
    # them (docs/design.md section 2: the box must cover these spreads), the rest is +-20% / +5%.
    "K_st": {"min": 1.30, "max": 1.66 * 1.2},
    "m_link": {"rel": 0.10},
    "L_link": {"min": 0.381, "max": 16.5 * 0.0254 * 1.05},
    "J_hub": {"rel": 0.15},
    "B_eq": {"min": 0.002, "max": 0.015},
    "eta_m": {"rel": 0.10},
    "eta_g": {"rel": 0.10},
    "K_t": {"rel": 0.10, "tie": ["K_m"]},  # K_t = K_m in SI for a DC motor
    "R_m": {"rel": 0.10},
    # What decides spillover on the rig: the damping of the link's modes (a steel ruler:
    # roughly 0.5-2 %) and the strain gauge's calibration (its gain potentiometer).
    "modal_damping": {"min": 0.005, "max": 0.02},
    "gauge_gain": {"rel": 0.05},
}
"""The default box: the robust-tuning issue's, widened where needed to cover Quanser's values,
with the modal damping and the gauge calibration of the sampled-loop issue."""

LOOP_PARAM_NAMES: tuple[str, ...] = ("modal_damping", "gauge_gain")
"""Uncertain quantities of the loop that runs that are not design-model parameters:
``modal_damping`` [-], the damping ratio of every link mode (0 to 0.2), and ``gauge_gain``
[-], the strain gauge's actual sensitivity over the one its conversion assumes (> 0)."""

LOOP_NOMINAL: dict[str, float] = {"modal_damping": 0.01, "gauge_gain": 1.0}
"""Their nominal values (1 % modal damping, a correctly calibrated gauge)."""

_LOOP_RANGES: dict[str, tuple[float, float]] = {"modal_damping": (0.0, 0.2)}
_KNOWN: tuple[str, ...] = (*PARAM_NAMES, *LOOP_PARAM_NAMES)


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """One sampled plant of the loop that runs.

    Attributes
    ----------
    params : FlexibleLinkParams
        Motor, gearbox, hub and link parameters (SI).
    modal_damping : float
        Damping ratio of every link mode [-] (default 0.01).
    gauge_gain : float
        Actual gauge sensitivity over the calibrated one [-] (default 1).
    """

    params: FlexibleLinkParams
    modal_damping: float = LOOP_NOMINAL["modal_damping"]
    gauge_gain: float = LOOP_NOMINAL["gauge_gain"]


@dataclass(frozen=True, kw_only=True)
class Interval:
    """One uncertain parameter (and the parameters tied to it).

    Attributes
    ----------
    name : str
        Parameter name (one of :data:`plant.parameters.PARAM_NAMES`).
    lo, hi : float
        Bounds, SI, 0 < lo < hi.
    tied : tuple of str
        Parameters that take the same value as ``name`` in every sample.
    """

    name: str
    lo: float
    hi: float
    tied: tuple[str, ...] = ()


def _draw_sobol(d: int, n: int, seed: int) -> np.ndarray:
    from scipy.stats import qmc

    engine = qmc.Sobol(d, scramble=True, seed=seed)
    with warnings.catch_warnings():  # balance warning for n not a power of 2
        warnings.simplefilter("ignore", UserWarning)
        return engine.random(n)


def _sobol_file(d: int, n: int, seed: int) -> Path | None:
    """The cache file of these points, None without a private cache folder."""
    import scipy  # light: the package, not scipy.stats

    folder = private_cache_folder("samples")
    if folder is None:
        return None
    return folder / f"sobol-d{d}-n{n}-seed{seed}-scipy{scipy.__version__}-numpy{np.__version__}.npy"


def sobol_points(d: int, n: int, seed: int) -> np.ndarray:
    """``n`` scrambled Sobol points of the unit cube [0, 1)^d, seeded: scipy's
    ``qmc.Sobol(d, scramble=True, seed=seed).random(n)``, the same numbers.

    Importing ``scipy.stats`` takes about 0.5 s, more than the rest of ``cltune simulate``
    or ``migrate``, which draw the default hold-out set (docs/performance.md): the points are
    stored in the cache folder (:func:`plant._io.cache_dir`, keyed by d, n, the seed and the
    scipy and numpy versions) and read from there by the next run. A missing, unreadable or
    malformed cache file is drawn again; a cache folder that cannot be written is skipped.
    Only an integer seed is cached (``None`` draws fresh points every call, as scipy does).
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        return _draw_sobol(d, n, seed)
    path = _sobol_file(d, n, int(seed))
    if path is None:  # no private cache folder (plant._io.private_cache_folder)
        return _draw_sobol(d, n, seed)
    with contextlib.suppress(ConfigError, ValueError, OSError):
        pts = np.load(io.BytesIO(read_bytes(path, "sample cache")), allow_pickle=False)
        if pts.shape == (n, d) and pts.dtype == np.float64 and ((pts >= 0) & (pts < 1)).all():
            return pts
    pts = _draw_sobol(d, n, seed)
    buf = io.BytesIO()
    np.save(buf, pts, allow_pickle=False)
    with contextlib.suppress(ConfigError, OSError):
        atomic_write_bytes(path, buf.getvalue())
    return pts


@dataclass(frozen=True, kw_only=True)
class UncertaintyBox:
    """A box of plant parameters around ``nominal``.

    Attributes
    ----------
    nominal : FlexibleLinkParams
        The parameters the controller is designed with.
    intervals : tuple of Interval
        The uncertain parameters; all others stay nominal.
    """

    nominal: FlexibleLinkParams
    intervals: tuple[Interval, ...]

    def __post_init__(self) -> None:
        if not self.intervals:
            raise ConfigError("uncertainty: expected at least one uncertain parameter, got none")
        seen: set[str] = set()
        for iv in self.intervals:
            for name in (iv.name, *iv.tied):
                if name not in _KNOWN:
                    raise ConfigError(
                        f"uncertainty.{name}: unknown parameter; known: {', '.join(_KNOWN)}"
                    )
                if name in seen:
                    raise ConfigError(f"uncertainty.{name}: appears more than once")
                seen.add(name)
            if iv.name in LOOP_PARAM_NAMES and iv.tied:
                raise ConfigError(f"uncertainty.{iv.name}.tie: a loop quantity cannot be tied")
            lo_ok = 0 <= iv.lo if iv.name == "modal_damping" else 0 < iv.lo
            if not (math.isfinite(iv.lo) and math.isfinite(iv.hi) and lo_ok and iv.lo < iv.hi):
                rule = "0 <= min < max" if iv.name == "modal_damping" else "0 < min < max"
                raise ConfigError(
                    f"uncertainty.{iv.name}: bounds must satisfy {rule}, got [{iv.lo!r}, {iv.hi!r}]"
                )
            if iv.name in _LOOP_RANGES:
                lo_r, hi_r = _LOOP_RANGES[iv.name]
                if iv.lo < lo_r or iv.hi > hi_r:
                    raise ConfigError(
                        f"uncertainty.{iv.name}: the range must lie within [{lo_r:g}, {hi_r:g}], "
                        f"got [{iv.lo!r}, {iv.hi!r}]"
                    )
            for name in (iv.name, *iv.tied):
                if name in ("eta_m", "eta_g") and iv.hi > 1.0:
                    raise ConfigError(
                        f"uncertainty.{iv.name}: an efficiency ({name}) bound must be <= 1, "
                        f"got {iv.hi!r}"
                    )

    @classmethod
    def from_spec(
        cls, spec: Mapping[str, Any], nominal: FlexibleLinkParams | None = None
    ) -> UncertaintyBox:
        """Build from a mapping ``name -> {rel = r} | {min = lo, max = hi}`` (+ ``tie``).

        ``rel = r`` means [nominal (1 - r), nominal (1 + r)]; efficiencies are capped at 1.
        """
        nominal = nominal or FlexibleLinkParams()
        intervals = []
        for name, item in spec.items():
            where = f"uncertainty.{name}"
            if name not in _KNOWN:
                raise ConfigError(f"{where}: unknown parameter; known: {', '.join(_KNOWN)}")
            if not isinstance(item, Mapping):
                raise ConfigError(f"{where}: expected a table {{rel = r}} or {{min = a, max = b}}")
            extra = sorted(set(item) - {"rel", "min", "max", "tie"})
            if extra:
                raise ConfigError(
                    f"{where}: unknown key(s) {', '.join(extra)}; "
                    "use rel, or min and max, and optionally tie"
                )
            nom = LOOP_NOMINAL[name] if name in LOOP_NOMINAL else getattr(nominal, name)
            if "rel" in item:
                if "min" in item or "max" in item:
                    raise ConfigError(f"{where}: give either rel or min/max, not both")
                r = probability(f"{where}.rel", item["rel"])
                lo, hi = nom * (1 - r), nom * (1 + r)
                if name in ("eta_m", "eta_g"):
                    hi = min(hi, 1.0)
            else:
                if "min" not in item or "max" not in item:
                    raise ConfigError(f"{where}: expected both min and max (or rel)")
                lo, hi = item["min"], item["max"]
                for key, v in (("min", lo), ("max", hi)):
                    real(f"{where}.{key}", v)
            tie = item.get("tie", [])
            if not isinstance(tie, list) or not all(isinstance(t, str) for t in tie):
                raise ConfigError(f"{where}.tie: expected a list of parameter names")
            intervals.append(Interval(name=name, lo=float(lo), hi=float(hi), tied=tuple(tie)))
        return cls(nominal=nominal, intervals=tuple(intervals))

    @classmethod
    def default(cls, nominal: FlexibleLinkParams | None = None) -> UncertaintyBox:
        """The default box, :data:`DEFAULT_BOX_SPEC`."""
        return cls.from_spec(DEFAULT_BOX_SPEC, nominal)

    @property
    def dimension(self) -> int:
        """Number of independent uncertain directions."""
        return len(self.intervals)

    def scenarios_at_unit(self, u: np.ndarray) -> list[Scenario]:
        """Scenarios (parameters, modal damping, gauge gain) at points ``u`` of the unit
        cube, shape (n, dimension)."""
        u = np.atleast_2d(np.asarray(u, dtype=float))
        out = []
        for row in u:
            changes: dict[str, float] = {}
            loop = dict(LOOP_NOMINAL)
            for iv, ui in zip(self.intervals, row, strict=True):
                value = iv.lo + float(ui) * (iv.hi - iv.lo)
                if iv.name in LOOP_PARAM_NAMES:
                    loop[iv.name] = value
                    continue
                for name in (iv.name, *iv.tied):
                    changes[name] = value
            out.append(Scenario(params=dataclasses.replace(self.nominal, **changes), **loop))
        return out

    def at_unit(self, u: np.ndarray) -> list[FlexibleLinkParams]:
        """Design parameters at points ``u`` of the unit cube, shape (n, dimension) (the
        loop quantities of the same points are in :meth:`scenarios_at_unit`)."""
        return [s.params for s in self.scenarios_at_unit(u)]

    def sample_scenarios(
        self, n: int, *, seed: int = 0, method: str = "sobol", corners: bool = False
    ) -> list[Scenario]:
        """:meth:`sample` with the loop quantities: the same points as whole scenarios."""
        return self.scenarios_at_unit(self._points(n, seed=seed, method=method, corners=corners))

    def sample(
        self, n: int, *, seed: int = 0, method: str = "sobol", corners: bool = False
    ) -> list[FlexibleLinkParams]:
        """``n`` quasi-random samples (scrambled Sobol or LHS, seeded), optionally + corners.

        Raises
        ------
        ConfigError
            If ``n`` < 1 (and no corners) or ``method`` is unknown.
        """
        return self.at_unit(self._points(n, seed=seed, method=method, corners=corners))

    def _points(self, n: int, *, seed: int, method: str, corners: bool) -> np.ndarray:
        whole("scenarios", n, lo=0 if corners else 1)
        if method not in SAMPLERS:
            raise ConfigError(f"sampler: expected one of {', '.join(SAMPLERS)}, got {method!r}")
        pts = np.zeros((0, self.dimension))
        if n > 0:
            if method == "sobol":
                pts = sobol_points(self.dimension, n, seed)
            else:
                from scipy.stats import qmc

                pts = qmc.LatinHypercube(self.dimension, seed=seed).random(n)
        if corners:
            pts = np.vstack([pts, self.corner_points()])
        return pts

    def corner_points(self) -> np.ndarray:
        """The 2^dimension corners of the unit cube, shape (2^d, d)."""
        return np.array(list(itertools.product((0.0, 1.0), repeat=self.dimension)))

    def vertices(self) -> list[FlexibleLinkParams]:
        """The box's 2^dimension vertices as parameter sets."""
        return self.at_unit(self.corner_points())

    def vertex_scenarios(self) -> list[Scenario]:
        """The box's 2^dimension vertices as scenarios (with the loop quantities)."""
        return self.scenarios_at_unit(self.corner_points())

    def to_spec(self) -> dict[str, dict[str, Any]]:
        """Absolute form of the box, for reports and provenance."""
        return {
            iv.name: {"min": iv.lo, "max": iv.hi, **({"tie": list(iv.tied)} if iv.tied else {})}
            for iv in self.intervals
        }
