"""The design model's matrices over a stack of parameter rows (eqs. 28-33, linearised).

:func:`design_matrices` maps :func:`plant.design_model.design_jacobians` over parameter rows
in one CasADi call: the (A, B) of the error dynamics e' = A e + B u of every row. The closed
loop of a gain row K is A + B K (the caller forms it; the matrices do not depend on K).
"""

from __future__ import annotations

import numpy as np

from plant.design_model import design_jacobians

__all__ = ["design_matrices"]


def design_matrices(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A_i, B_i) of the design model for parameter rows P (n, 11): shapes (n,4,4), (n,4,1).

    From :func:`plant.design_model.design_jacobians` (mapped over the rows).
    """
    n = P.shape[0]
    A, B = design_jacobians().map(n)(P.T)
    A = np.array(A.full()).reshape(4, n, 4).transpose(1, 0, 2)
    B = np.array(B.full()).reshape(4, n, 1).transpose(1, 0, 2)
    return A, B
