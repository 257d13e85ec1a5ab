"""Numeric blocks of the sampled-loop NLP, as CasADi callbacks with exact Jacobians.

The sampled-loop NLP (:class:`tuner.tuning.optimiser.TuneProblem` with ``loop.model = "sampled"``)
depends on the gains only through the gain row K (4 numbers). Its two expensive parts are
functions of K with Jacobians computed together:

- the smooth objective terms of every scenario: a CasADi function of K (``mapaccum``
  trajectories, mapped over scenarios) and its Jacobian, JIT-compiled when a C compiler
  works (:mod:`tuner.sim.native`), else run in CasADi's virtual machine;
- the smoothed decay rates of every scenario's sampled closed loop (eigenvalues and their
  perturbation gradients, :func:`tuner.sim.sampled_loop.smooth_decay_rate`), in numpy.

:class:`KBlock` wraps either as a ``casadi.Callback`` ``y = f(K)`` whose Jacobian callback
returns the matching dy/dK; value and Jacobian are computed once per K and cached, since
IPOPT asks for both at the same point.
"""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np

__all__ = ["KBlock"]

BlockFun = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


class _Cache:
    def __init__(self, fun: BlockFun, n_in: int) -> None:
        self.fun = fun
        self.key: bytes | None = None
        self.value = np.zeros(0)
        self.jac = np.zeros((0, n_in))
        self.calls = 0

    def __call__(self, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        K = np.asarray(K, dtype=float).ravel()
        key = K.tobytes()
        if key != self.key:
            value, jac = self.fun(K)
            self.value = np.asarray(value, dtype=float).ravel()
            self.jac = np.asarray(jac, dtype=float).reshape(self.value.size, K.size)
            self.key = key
            self.calls += 1
        return self.value, self.jac


class _Jacobian(ca.Callback):
    def __init__(self, name: str, cache: _Cache, n_in: int, n_out: int, opts: dict) -> None:
        ca.Callback.__init__(self)
        self._cache, self._n_in, self._n_out = cache, n_in, n_out
        self.construct(name, opts)

    def get_n_in(self) -> int:
        return 2

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._n_in, 1) if i == 0 else ca.Sparsity.dense(self._n_out, 1)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._n_out, self._n_in)

    def eval(self, arg: list[ca.DM]) -> list[ca.DM]:
        return [ca.DM(self._cache(np.array(arg[0]))[1])]


class KBlock(ca.Callback):
    """``y[n_out] = fun(x[n_in])`` as a CasADi function with the Jacobian ``fun`` returns.

    Parameters
    ----------
    name : str
    fun : callable
        ``fun(x) -> (y (n_out,), dy/dx (n_out, n_in))``.
    n_out : int
    n_in : int
        Size of the input (default 4: the gain row K; the specification block takes K and
        the target settling times).
    """

    def __init__(self, name: str, fun: BlockFun, n_out: int, n_in: int = 4) -> None:
        ca.Callback.__init__(self)
        self._n_in = int(n_in)
        self._cache = _Cache(fun, self._n_in)
        self._n_out = int(n_out)
        self._jac: _Jacobian | None = None  # kept alive while CasADi holds it
        self.construct(name, {})

    @property
    def evaluations(self) -> int:
        """How many distinct K the block has evaluated."""
        return self._cache.calls

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._n_in, 1)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._n_out, 1)

    def eval(self, arg: list[ca.DM]) -> list[ca.DM]:
        return [ca.DM(self._cache(np.array(arg[0]))[0])]

    def has_jacobian(self) -> bool:
        return True

    def get_jacobian(self, name: str, inames: list, onames: list, opts: dict) -> ca.Function:
        self._jac = _Jacobian(name, self._cache, self._n_in, self._n_out, opts)
        return self._jac
