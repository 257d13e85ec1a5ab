"""The five gains of the Controlled-Lagrangian law and the positivity inequalities (40)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.errors import ConfigError, GainsError
from plant.validation import real

__all__ = ["GAIN_MAX", "GAIN_NAMES", "PAPER_GAINS", "CLGains", "positivity_violations"]


GAIN_MAX = 1e6
"""Plausibility bound on each of the five gains, |gain| <= 1e6 (ten times the widest
``[bounds]`` of the default study, a3 <= 1e5; the paper's gains are about 100), for gains
that come from a user (gains files, ``cltune simulate --a1 ...``)."""


def positivity_violations(
    a1: float, a2: float, a3: float, epsilon: float, c0: float, margin: float = 0.0
) -> list[str]:
    """The inequalities of (40) (plus c0 > 0, eq. 22) that the gains break, as text.

    Parameters
    ----------
    margin : float
        Each quantity must exceed ``margin`` instead of 0 (``margin >= 0``).

    Returns
    -------
    list of str
        Empty when every inequality holds, else one entry per violated inequality,
        e.g. ``"a1*a3 - a2^2 > 0 (got -12)"``.
    """
    checks = (
        ("a1 > {m}", a1),
        ("a3 > {m}", a3),
        ("epsilon > {m}", epsilon),
        ("a1 + a2 > {m}", a1 + a2),
        ("a1*a3 - a2^2 > {m}", a1 * a3 - a2 * a2),  # a2**2 raises on overflow, * gives inf
        ("c0 > {m}", c0),
    )
    m = f"{margin:g}"
    return [f"{rule.format(m=m)} (got {value:.6g})" for rule, value in checks if not value > margin]


@dataclass(frozen=True, kw_only=True)
class CLGains:
    """Gains of the CL law: M_hat^{-1} = [[a1, a2], [a2, a3]] (35), epsilon (38), c0 (22).

    Refuses, naming the field, a gain that is not finite, and, naming the inequality, any
    set that breaks (40) or has c0 <= 0. (The optimiser's coordinates map to any positive
    size; the plausibility bound :data:`GAIN_MAX` is checked where gains come from a user:
    the gains file and the command line.)

    Attributes
    ----------
    a1, a2, a3 : float
        Entries of the inverse shaped inertia M_hat^{-1} [1 / (kg m^2)]; shape kinetic energy.
    epsilon : float
        Stiffness of the artificial spring in U_hat, eq. (38) [J / rad^2 per unit of
        M_hat^{-1} scaling, i.e. 1/s^2 in the paper's normalisation]; shapes potential energy.
    c0 : float
        Damping-injection gain of u_hat = -c0 W_hat^T q_dot, eq. (22) [-].
    """

    a1: float = 108.0
    a2: float = -100.0
    a3: float = 101.0
    epsilon: float = 30.0
    c0: float = 0.2

    def __post_init__(self) -> None:
        for name in GAIN_NAMES:
            object.__setattr__(self, name, real(name, getattr(self, name)))
        bad = positivity_violations(self.a1, self.a2, self.a3, self.epsilon, self.c0)
        if bad:
            raise GainsError(
                "gains break the positivity inequalities (40)/(22): "
                + "; ".join(bad)
                + f" for a1={self.a1:g}, a2={self.a2:g}, a3={self.a3:g}, "
                f"epsilon={self.epsilon:g}, c0={self.c0:g}"
            )

    def to_vector(self) -> np.ndarray:
        """Gains as a vector in the order of :data:`GAIN_NAMES`, shape (5,)."""
        return np.array([getattr(self, n) for n in GAIN_NAMES], dtype=float)

    @classmethod
    def from_vector(cls, v: Any) -> CLGains:
        """Inverse of :meth:`to_vector`."""
        v = np.asarray(v, dtype=float).ravel()
        if v.size != len(GAIN_NAMES):
            raise ConfigError(f"gains vector: expected {len(GAIN_NAMES)} values, got {v.size}")
        return cls(**dict(zip(GAIN_NAMES, v.tolist(), strict=True)))

    def to_dict(self) -> dict[str, float]:
        """The gains as a plain dict (the ``gains`` object of the gains file)."""
        return {n: getattr(self, n) for n in GAIN_NAMES}

    def replace(self, **changes: float) -> CLGains:
        """A copy with some gains changed (validated again)."""
        return dataclasses.replace(self, **changes)


GAIN_NAMES: tuple[str, ...] = ("a1", "a2", "a3", "epsilon", "c0")
"""Order of the gains vector used by every symbolic function."""

PAPER_GAINS = CLGains()
"""The paper's main gains: a1 = 108, a2 = -100, a3 = 101, epsilon = 30, c0 = 0.2."""
