"""The numpy checks of a Lyapunov matrix (no solver): what the certificates report is what
these functions verify, never a solver's status."""

from __future__ import annotations

import numpy as np
import scipy.linalg

__all__ = ["decay_rate_of", "lyapunov_contraction", "spectral_radius_of"]


def decay_rate_of(P: np.ndarray, A: np.ndarray) -> np.ndarray:
    """For each A_i (n, 4, 4): the largest alpha with A_i^T P + P A_i <= -2 alpha P.

    alpha_i = -lambda_max(L^{-1} (A_i^T P + P A_i) L^{-T}) / 2 with P = L L^T: the decay
    rate of V = e^T P e along e' = A_i e. Raises ``numpy.linalg.LinAlgError`` if P is not
    positive definite.
    """
    L = np.linalg.cholesky(0.5 * (P + P.T))
    Li = np.linalg.inv(L)
    M = np.einsum("nji,jk->nik", A, P) + np.einsum("ij,njk->nik", P, A)
    S = Li @ M @ Li.T
    return -0.5 * np.linalg.eigvalsh(0.5 * (S + S.transpose(0, 2, 1)))[:, -1]


def lyapunov_contraction(P: np.ndarray, A: np.ndarray) -> np.ndarray:
    """For each A_i of ``A`` (n, m, m): the contraction r_i of V = xi^T P xi along
    xi_(k+1) = A_i xi_k, the least r with A_i^T P A_i <= r^2 P [-].

    r_i = ||L^T A_i L^-T||_2 with P = L L^T (largest singular value, numpy); V(A_i xi) <=
    r_i^2 V(xi), so r_i < 1 proves stability and r_i >= spectral radius of A_i. Raises
    ``numpy.linalg.LinAlgError`` if P is not positive definite.
    """
    L = np.linalg.cholesky(0.5 * (P + P.T))
    Li = scipy.linalg.solve_triangular(L, np.eye(L.shape[0]), lower=True)
    return np.linalg.norm(L.T @ A @ Li.T, ord=2, axis=(1, 2))


def spectral_radius_of(A: np.ndarray) -> np.ndarray:
    """Spectral radius of every matrix of a stack (S, m, m) [-]."""
    return np.max(np.abs(np.linalg.eigvals(A)), axis=1)
