"""Physical parameters of the flexible link (Table 1 of the paper), SI units.

The derived quantities (J_link, beta, D_eq) are written once, as functions of any object
with the parameter attributes, so the same formula serves floats (the dataclass) and CasADi
symbols (the symbolic models): one implementation of each piece of physics.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np

from plant._io import atomic_write_text, read_toml
from plant.errors import ConfigError
from plant.validation import positive, real, shown

if TYPE_CHECKING:
    import casadi as ca

__all__ = [
    "ACTUATOR_LIMIT_V",
    "INCH",
    "PARAMS_TOML_HEADER",
    "PARAM_NAMES",
    "PLAUSIBLE_FACTOR",
    "PLAUSIBLE_RANGES",
    "VOLTAGE_LIMIT_MAX_V",
    "FlexibleLinkParams",
    "back_emf_damping",
    "equivalent_damping",
    "link_inertia",
    "plausible_parameter",
    "symbolic_params",
    "voltage_limit",
    "voltage_to_torque",
]

INCH = 0.0254
"""One inch in metres."""

ACTUATOR_LIMIT_V = 4.2
"""The experiment's actuator clamp [V]: the motor command is limited to +-4.2 V (paper,
Section 5). The one source of the default ``v_max`` / ``voltage_limit_V`` everywhere."""

VOLTAGE_LIMIT_MAX_V = 24.0
"""The largest plausible clamp [V]: the 24 V supply of the SRV02's power amplifiers (Quanser
UPM-2405; the motor itself is rated 6 V). A ``voltage_limit_V`` above it was not meant for
this plant. It is a plausibility bound of the file and the flags, not the rig's own output
limit, which the rig checks (lower) when it opens."""


def voltage_limit(field: str, value: Any) -> float:
    """A clamp [V]: a finite number in (0, :data:`VOLTAGE_LIMIT_MAX_V`]."""
    return real(field, value, lo=0.0, lo_open=True, hi=VOLTAGE_LIMIT_MAX_V)


def link_inertia(p: Any) -> Any:
    """J_link = m L^2 / 3 [kg m^2]: a uniform bar about its end (text after eq. 29)."""
    return p.m_link * p.L_link**2 / 3.0


def voltage_to_torque(p: Any) -> Any:
    """beta = eta_m eta_g K_t K_g / R_m [N m / V], the voltage gain of eq. (31)."""
    return p.eta_m * p.eta_g * p.K_t * p.K_g / p.R_m


def back_emf_damping(p: Any) -> Any:
    """eta_m eta_g K_t K_g^2 K_m / R_m [N m s / rad], the back-EMF part of eq. (31)."""
    return p.eta_m * p.eta_g * p.K_t * p.K_g**2 * p.K_m / p.R_m


def equivalent_damping(p: Any) -> Any:
    """D_eq = B_eq + back-EMF damping [N m s / rad], the brace in eq. (33)."""
    return p.B_eq + back_emf_damping(p)


@dataclass(frozen=True, kw_only=True)
class FlexibleLinkParams:
    """Parameters of the SRV02 + flexible-link design model, eqs. (28)-(33).

    Defaults are Table 1 of the paper, converted to SI.

    Attributes
    ----------
    m_link : float
        Link mass [kg] (Table 1: 65 g).
    L_link : float
        Link length [m] (Table 1: 16.5 in = 0.4191 m).
    J_hub : float
        Moment of inertia of the hub/base devices [kg m^2] (Table 1: 2.086 g m^2).
    K_st : float
        Link stiffness of the first flexible mode [N m / rad] (Table 1: 1.66).
    B_eq : float
        Viscous damping at the hub (output side) [N m s / rad] (Table 1: 0.004).
    eta_m : float
        Motor efficiency [-], in (0, 1] (Table 1: 0.69).
    eta_g : float
        Gearbox efficiency [-], in (0, 1] (Table 1: 0.9).
    K_t : float
        Motor torque constant [N m / A] (Table 1: 0.00767).
    K_m : float
        Motor back-EMF constant [V s / rad] (Table 1: 0.00767).
    K_g : float
        Total gear ratio [-] (Table 1: 70).
    R_m : float
        Motor armature resistance [Ohm] (Table 1: 2.6).
    """

    m_link: float = 0.065
    L_link: float = 16.5 * INCH
    J_hub: float = 2.086e-3
    K_st: float = 1.66
    B_eq: float = 0.004
    eta_m: float = 0.69
    eta_g: float = 0.9
    K_t: float = 0.00767
    K_m: float = 0.00767
    K_g: float = 70.0
    R_m: float = 2.6

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, positive(f.name, getattr(self, f.name)))
        for name in ("eta_m", "eta_g"):
            if getattr(self, name) > 1.0:
                raise ConfigError(f"{name}: an efficiency must be <= 1, got {getattr(self, name)}")

    # --- derived quantities (same formulas as the symbolic models) -----------------------
    @property
    def J_link(self) -> float:
        """Link inertia about the hub axis, m L^2 / 3 [kg m^2]."""
        return float(link_inertia(self))

    @property
    def beta(self) -> float:
        """Voltage-to-torque gain of eq. (31) [N m / V]."""
        return float(voltage_to_torque(self))

    @property
    def D_eq(self) -> float:
        """Equivalent hub damping of eq. (33), B_eq + back-EMF part [N m s / rad]."""
        return float(equivalent_damping(self))

    # --- vector / file forms ------------------------------------------------------------
    def to_vector(self) -> np.ndarray:
        """Parameters as a float vector in the order of :data:`PARAM_NAMES`, shape (11,)."""
        return np.array([getattr(self, n) for n in PARAM_NAMES], dtype=float)

    @classmethod
    def from_vector(cls, v: Any) -> FlexibleLinkParams:
        """Inverse of :meth:`to_vector`."""
        v = np.asarray(v, dtype=float).ravel()
        if v.size != len(PARAM_NAMES):
            raise ConfigError(f"parameter vector: expected {len(PARAM_NAMES)} values, got {v.size}")
        return cls(**dict(zip(PARAM_NAMES, v.tolist(), strict=True)))

    def to_dict(self) -> dict[str, float]:
        """Every field, SI, as a plain dict."""
        return {n: getattr(self, n) for n in PARAM_NAMES}

    @classmethod
    def from_mapping(cls, data: Any, *, where: str = "parameters") -> FlexibleLinkParams:
        """Build from a mapping read from a file (missing names = Table 1).

        Unknown names are refused with the list of known ones, and every value must lie in
        its :data:`PLAUSIBLE_RANGES` (:func:`plausible_parameter`); errors start with
        ``where``.
        """
        if not isinstance(data, dict):
            kind = type(data).__name__
            raise ConfigError(
                f"{where}: expected a table of parameters (name: value), got {shown(data)} ({kind})"
            )
        unknown = sorted(set(data) - set(PARAM_NAMES))
        if unknown:
            raise ConfigError(
                f"{where}: unknown parameter(s) {', '.join(map(str, unknown))}; "
                f"known: {', '.join(PARAM_NAMES)}"
            )
        try:
            values = {name: plausible_parameter(name, value) for name, value in data.items()}
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        return dataclasses.replace(cls(), **values)

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> FlexibleLinkParams:
        """Read a TOML file with a ``[parameters]`` table (SI values; missing = Table 1)."""
        path = Path(path)
        data = read_toml(path, "parameters file")
        table = data.get("parameters")
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: expected a [parameters] table")
        return cls.from_mapping(table, where=f"{path} [parameters]")

    def to_toml(self, path: str | os.PathLike[str]) -> Path:
        """Atomically write a TOML file that :meth:`from_toml` reads back exactly."""
        lines = [PARAMS_TOML_HEADER, "[parameters]"]
        lines += [f"{n} = {getattr(self, n)!r}" for n in PARAM_NAMES]
        return atomic_write_text(path, "\n".join(lines) + "\n")


PARAMS_TOML_HEADER = "# cltune flexible-link parameters, SI units"
"""The first line of a parameters TOML cltune writes (:meth:`FlexibleLinkParams.to_toml`), by
which ``cltune identify`` knows a file it may replace."""

PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(FlexibleLinkParams))
"""Order of the parameter vector used by every symbolic function."""

PLAUSIBLE_FACTOR = 100.0
"""How far from Table 1 a parameter read from a file may lie: a factor either side."""

PLAUSIBLE_RANGES: dict[str, tuple[float, float]] = {
    **{
        f.name: (f.default / PLAUSIBLE_FACTOR, f.default * PLAUSIBLE_FACTOR)
        for f in dataclasses.fields(FlexibleLinkParams)
    },
    "eta_m": (0.01, 1.0),  # an efficiency: at most 1
    "eta_g": (0.01, 1.0),
}
"""The one table of plausible parameter values [SI], (lo, hi) inclusive, for every parameter
read from a file: a gains file's ``nominal_parameters``, a ``--params`` TOML, a study's or a
tune config's ``[parameters]``, a rig log's header (:meth:`FlexibleLinkParams.from_mapping`).

Each parameter may lie a factor :data:`PLAUSIBLE_FACTOR` (100) either side of Table 1, the
efficiencies eta_m and eta_g in [0.01, 1]:

=========  ===============  ===============  ==================
parameter  low              high             unit
=========  ===============  ===============  ==================
m_link     6.5e-4           6.5              kg
L_link     4.191e-3         41.91            m
J_hub      2.086e-5         0.2086           kg m^2
K_st       0.0166           166              N m / rad
B_eq       4e-5             0.4              N m s / rad
eta_m      0.01             1                -
eta_g      0.01             1                -
K_t        7.67e-5          0.767            N m / A
K_m        7.67e-5          0.767            V s / rad
K_g        0.7              7000             -
R_m        0.026            260              Ohm
=========  ===============  ===============  ==================

Outside it the design model is not this plant (and its numbers overflow: ``K_st = 1e300`` or
``m_link = 1e-300`` give NaN metrics). :class:`FlexibleLinkParams` itself only requires > 0,
so studies and limit cases (``B_eq = 1e-12``) can build any positive plant in code.
"""


def plausible_parameter(name: str, value: Any) -> float:
    """``value`` of the parameter ``name`` if it lies in its :data:`PLAUSIBLE_RANGES`
    (``"K_st: must be finite and in [0.0166, 166], got 1e+300"``)."""
    lo, hi = PLAUSIBLE_RANGES[name]
    return real(name, value, lo=lo, hi=hi)


def symbolic_params(prefix: str = "p") -> tuple[ca.SX, SimpleNamespace]:
    """A symbolic parameter vector and a namespace giving each entry by name.

    Returns
    -------
    p : casadi.SX, shape (11, 1)
        Symbols in the order of :data:`PARAM_NAMES`.
    ns : SimpleNamespace
        ``ns.K_st`` etc. are the entries of ``p``, usable with the derived-quantity functions.
    """
    import casadi as ca  # here, so that the numeric side of plant never loads CasADi

    p = ca.SX.sym(prefix, len(PARAM_NAMES))
    return p, SimpleNamespace(**{n: p[i] for i, n in enumerate(PARAM_NAMES)})
