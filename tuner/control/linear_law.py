"""The interface every controller shares: a linear state feedback on the error state.

For this plant the CL law (23), partial feedback linearisation and LQR are all linear in the
error state e = [alpha, theta - theta_d, alpha_dot, theta_dot], so a controller is a gain row
``K`` and the commanded voltage is ``V = K . e`` before the clamp at +-V_max.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from plant.errors import ConfigError
from plant.validation import choice

__all__ = [
    "ERROR_STATE_NAMES",
    "FRICTION_MODES",
    "FrictionMode",
    "LinearLaw",
    "check_friction",
    "gain_row",
]

FrictionMode = Literal["compensate", "keep"]
FRICTION_MODES: tuple[str, ...] = ("compensate", "keep")
"""``compensate``: the law cancels D_eq (F_hat = 0, the paper's choice);
``keep``: the law ignores D_eq, which then keeps acting on the plant."""

ERROR_STATE_NAMES: tuple[str, ...] = ("alpha", "theta_error", "alpha_dot", "theta_dot")


def check_friction(friction: str) -> str:
    """Return ``friction`` if it is a known mode, else raise :class:`ConfigError`."""
    return choice("friction", friction, FRICTION_MODES)


def gain_row(K: object) -> np.ndarray:
    """``K`` as a float array of 4 finite gains [V/rad, V s/rad].

    Raises
    ------
    ConfigError
        ``K`` is not 4 finite numbers.
    """
    row = np.asarray(K, dtype=float).reshape(-1)
    if row.shape != (4,) or not np.all(np.isfinite(row)):
        raise ConfigError(f"K: expected 4 finite numbers, got {row!r}")
    return row


@dataclass(frozen=True, kw_only=True)
class LinearLaw:
    """A linear state-feedback law V = K . e on the error state.

    Attributes
    ----------
    name : str
        Short controller name, e.g. ``"cl"``, ``"pfl"``, ``"lqr"``.
    K : ndarray, (4,)
        Gains [V/rad, V/rad, V s/rad, V s/rad] in the order of :data:`ERROR_STATE_NAMES`.
    label : str
        Human-readable description for legends and reports.
    details : dict
        Design data (gains, weights, friction mode) kept for reports and files.
    """

    name: str
    K: np.ndarray
    label: str = ""
    details: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", gain_row(self.K))
