"""Stability margins of the sampled loop that runs, broken at the plant input.

The loop of :mod:`tuner.sim.sampled_loop` (ZOH plant, derivative filters, alpha from the
gauge or the tip, the loop's ``delay_samples``), unsaturated, is cut at the applied voltage:
L(z) is the transfer from the voltage entering the plant to *minus* the voltage the law
commands, so that the closed loop is 1 / (1 + L) (negative feedback, as python-control's
``feedback(L, 1)``). Per scenario (docs/margins.md):

- classical margins at every crossing of the frequency response on 0 < w <= pi / T: the
  phase margin at every |L| = 1 crossing, the lower and upper gain margins (the nearest
  real factors k < 1 < k' at which k L passes through -1, from the -180 deg crossings);
- the balanced disk margin alpha = 1 / max_w |S - 1/2| = min_w 2 |1 + L| / |1 - L| (skew 0,
  Seiler, Packard and Gahinet 2020; as ``control.disk_margins``), with the gain
  +-20 log10((2 + alpha) / (2 - alpha)) dB and phase +-2 atan(alpha / 2) it guarantees
  together, and the modulus margin min_w |1 + L|;
- the exact delay margin: the largest extra input delay tau (whole samples and a fraction)
  for which the delayed sampled-data loop stays stable, from the exact discretisation of
  the delayed ZOH input (modified z-transform), by scanning tau in steps of
  :data:`DELAY_STEP` samples and bisecting the first loss of stability.

Margins of a loop that is not stable at tau = 0 are 0 (disk, delay, phase) and 1 (gain).
The frequency response is evaluated from the plant's eigen-decomposition on a log grid
made denser around every lightly damped plant mode; minima and crossings are refined by
golden-section search and bisection.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.errors import ConfigError
from plant.validation import finite_array
from tuner.sim.sampled_loop import SampledPlants, continuous_plants, spectral_radius

__all__ = [
    "DELAY_MAX_SAMPLES",
    "DELAY_STEP",
    "METRICS",
    "LoopMargins",
    "closed_loop_radius",
    "delay_margin",
    "delayed_loop_matrices",
    "frequency_grid",
    "frequency_response",
    "frozen",
    "loop_margins",
    "plants_memo",
]

DELAY_STEP = 0.25
"""Scan step of the delay margin [samples]. Stability is assumed not to be lost and regained
within one step: a quarter sample turns the loop's phase by 9 deg at 100 Hz, above every
|L| = 1 crossing of this loop (the third link mode is at 65-75 Hz)."""

DELAY_MAX_SAMPLES = 5.0
"""Largest extra delay scanned [samples] (5 ms at 1 kHz, five times the one sample a board
may add); a loop still stable there reports ``inf``, printed as "> 5 samples"."""

METRICS: tuple[str, ...] = (
    "disk",
    "modulus",
    "gain_lower",
    "gain_upper",
    "phase_deg",
    "delay_s",
)
"""The margins of :class:`LoopMargins`, each worst at its smallest value but ``gain_lower``
(worst at its largest: the factor closest to 1 from below)."""

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0

MEMO_MAX_POINTS = 1_600_000
"""Largest grid (scenarios x frequencies) whose K-independent frequency-response parts
:func:`frequency_response` keeps for the next gain row (4 complex arrays, ~100 MB at most:
the 2048 box corners on the margin constraints' grid fit)."""

_MEMO: dict[int, tuple[weakref.ref, dict[Any, Any]]] = {}


def plants_memo(plants: SampledPlants) -> dict[Any, Any]:
    """What has been computed already for this ``plants`` object, kept while it lives: here
    the K-independent eigen-decompositions, frequency grids and grid responses; callers may
    keep results of a gain row under their own keys (the spec tuner's exact checks). The same
    arithmetic on the same arrays: results are bit-identical to computing them again.
    A :class:`SampledPlants` is treated as immutable (it is a frozen dataclass)."""
    key = id(plants)
    entry = _MEMO.get(key)
    if entry is not None and entry[0]() is plants:
        return entry[1]
    memo: dict[Any, Any] = {}
    _MEMO[key] = (weakref.ref(plants, lambda _, k=key: _MEMO.pop(k, None)), memo)
    return memo


def frozen(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """The arrays, made read-only (what :func:`plants_memo` keeps must not be changed)."""
    for a in arrays:
        a.setflags(write=False)
    return arrays


def closed_loop_radius(K: Any, plants: SampledPlants) -> np.ndarray:
    """:func:`tuner.sim.sampled_loop.spectral_radius` of every scenario, kept with ``plants``
    for the same K (read-only): the exchange, the margins and the exact checks of one gain
    row read the same eigenvalues once."""
    K = _gain(K)
    memo = plants_memo(plants)
    key = ("radius", K.tobytes())
    if key not in memo:
        memo[key] = frozen(spectral_radius(K, plants))[0]
    return memo[key]


def _gain(K: Any) -> np.ndarray:
    return finite_array("K", np.ravel(np.asarray(K, dtype=float)), shape=(4,))


@dataclass(frozen=True)
class _Modal:
    """The plant's eigen-decomposition and the law, for L at any frequency."""

    lam: np.ndarray  # (S, nx) eigenvalues of Phi
    r_meas: np.ndarray  # (S, nx) residues of alpha-read / V
    r_theta: np.ndarray  # (S, nx) residues of theta / V
    K: np.ndarray
    filt: tuple[np.ndarray, ...]
    delay: int
    dt: float

    def parts(self, w: np.ndarray, rows: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """The K-independent parts of L at w: (alpha-read / V, theta / V, the derivative
        filter D(z), z^-delay), each (S, n) or (n,)."""
        sl = slice(None) if rows is None else rows
        lam, rm, rt = self.lam[sl], self.r_meas[sl], self.r_theta[sl]
        z = np.exp(1j * np.broadcast_to(w, (lam.shape[0], np.shape(w)[-1])) * self.dt)
        ym = np.zeros(z.shape, complex)
        yt = np.zeros(z.shape, complex)
        for i in range(lam.shape[1]):
            p = 1.0 / (z - lam[:, i : i + 1])
            ym += rm[:, i : i + 1] * p
            yt += rt[:, i : i + 1] * p
        Af, Bf, Cf, Df = self.filt  # D(z) = Cf (zI - Af)^-1 Bf + Df, a 2x2 solve by hand
        a, b, c, d = Af[0, 0], Af[0, 1], Af[1, 0], Af[1, 1]
        det = (z - a) * (z - d) - b * c
        x0 = ((z - d) * Bf[0] + b * Bf[1]) / det
        x1 = (c * Bf[0] + (z - a) * Bf[1]) / det
        D = Cf[0] * x0 + Cf[1] * x1 + Df
        return ym, yt, D, z ** (-self.delay)

    def combine(self, parts: tuple[np.ndarray, ...]) -> np.ndarray:
        """L from :meth:`parts` and the law's K."""
        ym, yt, D, zd = parts
        K = self.K
        return -((K[0] + K[2] * D) * ym + (K[1] + K[3] * D) * yt) * zd

    def __call__(self, w: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """L(e^{j w T}) at w [rad/s], (S, n) or (n,); ``rows``: those scenarios only."""
        return self.combine(self.parts(w, rows))


def _modal(K: Any, plants: SampledPlants) -> _Modal:
    memo = plants_memo(plants)
    if "modal" not in memo:
        nx = 2 * plants.loop.n_modes + 2
        Phi = plants.F[:, :nx, :nx]
        Gamma = plants.F[:, :nx, -1] if plants.loop.delay_samples else plants.G[:, :nx]
        lam, V = np.linalg.eig(Phi)
        g = np.linalg.solve(V, Gamma[:, :, None].astype(complex))[:, :, 0]
        cm = np.einsum("sm,smi->si", plants.c_meas[:, :nx], V)
        ct = np.einsum("sm,smi->si", plants.c_theta[:, :nx], V)
        memo["modal"] = frozen(lam, cm * g, ct * g)
    lam, rm, rt = memo["modal"]
    filt = plants.loop.filter().state_space()
    return _Modal(lam, rm, rt, _gain(K), filt, plants.loop.delay_samples, plants.loop.dt)


def frequency_grid(plants: SampledPlants, n: int = 1500) -> np.ndarray:
    """Per-scenario frequencies [rad/s], (S, n + 49 N), sorted: a log grid from 0.01 Hz to the
    Nyquist frequency pi / T, plus 49 points across each lightly damped plant mode
    (w_n (1 + 6 zeta u), -1 <= u <= 1). Read-only (kept for the same ``plants`` and n)."""
    memo = plants_memo(plants)
    if ("grid", n) not in memo:
        memo["grid", n] = frozen(_frequency_grid(plants, n))[0]
    return memo["grid", n]


def _frequency_grid(plants: SampledPlants, n: int) -> np.ndarray:
    T = plants.loop.dt
    wN = math.pi / T
    base = np.logspace(math.log10(2 * math.pi * 1e-2), math.log10(wN), n)
    nx = 2 * plants.loop.n_modes + 2
    s = np.log(np.linalg.eigvals(plants.F[:, :nx, :nx]).astype(complex)) / T
    s = np.where(s.imag > 0, s, np.nan)  # one of each pair
    order = np.argsort(-np.abs(s.imag), axis=1)[:, : plants.loop.n_modes]
    s = np.take_along_axis(s, order, axis=1)
    wn = np.abs(s)
    zeta = np.clip(-s.real / wn, 1e-4, 0.05)
    u = np.linspace(-1.0, 1.0, 49)
    local = (wn[:, :, None] * (1 + 6 * zeta[:, :, None] * u)).reshape(plants.size, -1)
    local = np.where(np.isfinite(local), np.clip(local, base[0], wN), wN)
    return np.sort(np.concatenate([np.broadcast_to(base, (plants.size, n)), local], 1), 1)


def _chunked(model: _Modal, w: np.ndarray, size: int = 64) -> np.ndarray:
    """model(w) in blocks of ``size`` scenarios (the arrays stay in cache: ~3x faster)."""
    return model.combine(_chunked_parts(model, w, size))


def _chunked_parts(model: _Modal, w: np.ndarray, size: int = 64) -> tuple[np.ndarray, ...]:
    """:meth:`_Modal.parts` at w, (S, n) each, in blocks of ``size`` scenarios."""
    S = model.lam.shape[0]
    w = np.broadcast_to(w, (S, w.shape[-1]))
    out = tuple(np.empty(w.shape, complex) for _ in range(4))
    for a in range(0, S, size):
        rows = np.arange(a, min(S, a + size))
        for o, p in zip(out, model.parts(w[rows], rows), strict=True):
            o[rows] = p
    return out


def frequency_response(K: Any, plants: SampledPlants, w: np.ndarray) -> np.ndarray:
    """L(e^{j w T}) of every scenario at ``w`` [rad/s] ((n,) or (S, n)), (S, n) complex.
    The K-independent parts are kept for the next gain row on the same ``plants`` and w
    (up to :data:`MEMO_MAX_POINTS` points)."""
    model = _modal(K, plants)
    w = np.asarray(w, dtype=float)
    if plants.size * w.shape[-1] > MEMO_MAX_POINTS:
        return _chunked(model, w)
    memo = plants_memo(plants)
    key = ("response", w.shape, hash(w.tobytes()))
    entry = memo.get(key)
    if entry is None or not np.array_equal(entry[0], w):
        entry = (frozen(w.copy())[0], frozen(*_chunked_parts(model, w)))
        memo[key] = entry
    return model.combine(entry[1])


def _disk(L: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return 2.0 * np.abs(1.0 + L) / np.abs(1.0 - L)


def _golden_min(f: Any, lo: np.ndarray, hi: np.ndarray, iters: int = 36) -> np.ndarray:
    """Minimiser of f on each bracket [lo, hi] (arrays of the same shape), vectorised
    golden-section search (one evaluation of f per iteration)."""
    a, b = lo.astype(float), hi.astype(float)
    c, d = b - _GOLDEN * (b - a), a + _GOLDEN * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(iters):
        left = fc < fd  # the minimum is in [a, d]
        a, b = np.where(left, a, c), np.where(left, d, b)
        c, d = np.where(left, b - _GOLDEN * (b - a), d), np.where(left, c, a + _GOLDEN * (b - a))
        fx = f(np.where(left, c, d))
        fc, fd = np.where(left, fx, fd), np.where(left, fc, fx)
    return (a + b) / 2


def _refined_min(model: _Modal, w: np.ndarray, g: np.ndarray, fn: Any) -> tuple[Any, Any]:
    """(min, argmin w) of fn(L) per scenario, refined around its 3 best grid minima."""
    S, n = g.shape
    best = np.argsort(g, axis=1)[:, :3]
    lo = np.take_along_axis(w, np.clip(best - 1, 0, n - 1), 1)
    hi = np.take_along_axis(w, np.clip(best + 1, 0, n - 1), 1)
    rows = np.arange(S)

    def f(x: np.ndarray) -> np.ndarray:
        return fn(model(x, rows))

    x = _golden_min(f, lo, hi)
    vals = f(x)
    j = np.argmin(vals, 1)
    return vals[rows, j], x[rows, j]


def _roots(model: _Modal, w: np.ndarray, h: np.ndarray, fn: Any) -> tuple[np.ndarray, ...]:
    """Every sign change of h = fn(L) on the grid, bisected: (scenario, w) arrays."""
    s, i = np.nonzero(np.signbit(h[:, :-1]) != np.signbit(h[:, 1:]))
    a, b = w[s, i], w[s, i + 1]
    ha = h[s, i]
    for _ in range(50):
        m = (a + b) / 2
        hm = fn(model(m[:, None], s)[:, 0])
        same = np.signbit(hm) == np.signbit(ha)
        a, ha = np.where(same, m, a), np.where(same, hm, ha)
        b = np.where(same, b, m)
    return s, (a + b) / 2


@dataclass(frozen=True)
class LoopMargins:
    """Margins of S scenarios of one loop (one alpha reading); arrays of shape (S,).

    Attributes
    ----------
    stable : bool array
        The unsaturated closed loop is stable (spectral radius < 1).
    disk, disk_freq_hz
        Balanced disk margin alpha [-] and where it is smallest [Hz].
    modulus, modulus_freq_hz
        min |1 + L| [-] and where [Hz].
    gain_lower, gain_upper, gain_lower_freq_hz, gain_upper_freq_hz
        Gain factors k < 1 < k' [-] at which k L reaches -1 (0 and inf when none) and the
        -180 deg crossings where they occur [Hz] (nan when none).
    phase_deg, phase_freq_hz
        The phase margin of smallest magnitude over the |L| = 1 crossings [deg] and its
        crossing [Hz] (inf and nan when |L| never crosses 1).
    crossings : list of ndarray
        Per scenario, rows [frequency Hz, phase margin deg] of every |L| = 1 crossing.
    delay_s
        Exact delay margin [s] (inf: stable up to :data:`DELAY_MAX_SAMPLES`).
    dt : float
        Loop period T [s].
    """

    stable: np.ndarray
    disk: np.ndarray
    disk_freq_hz: np.ndarray
    modulus: np.ndarray
    modulus_freq_hz: np.ndarray
    gain_lower: np.ndarray
    gain_upper: np.ndarray
    gain_lower_freq_hz: np.ndarray
    gain_upper_freq_hz: np.ndarray
    phase_deg: np.ndarray
    phase_freq_hz: np.ndarray
    crossings: list[np.ndarray]
    delay_s: np.ndarray
    dt: float

    @property
    def disk_gain_db(self) -> np.ndarray:
        """Gain change [dB] (+-) the disk margin guarantees together with the phase."""
        a = self.disk
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(a < 2, 20 * np.log10((2 + a) / (2 - a)), np.inf)

    @property
    def disk_phase_deg(self) -> np.ndarray:
        """Phase change [deg] (+-) the disk margin guarantees, 2 atan(alpha / 2)."""
        return np.degrees(2 * np.arctan(self.disk / 2))

    @property
    def delay_samples(self) -> np.ndarray:
        """Delay margin in loop periods [-]."""
        return self.delay_s / self.dt

    def worst(self, metric: str) -> int:
        """Index of the worst scenario for ``metric`` (one of :data:`METRICS`)."""
        if metric not in METRICS:
            raise ConfigError(f"metric: expected one of {', '.join(METRICS)}, got {metric!r}")
        v = getattr(self, metric)
        if metric == "phase_deg":
            v = np.abs(v)
        return int(np.argmax(v) if metric == "gain_lower" else np.argmin(v))

    def record(self, i: int) -> dict[str, Any]:
        """Every margin of scenario ``i`` as plain data (units in the keys)."""
        out: dict[str, Any] = {"stable": bool(self.stable[i])}
        for key, name in _RECORD:
            value = getattr(self, name)[i]
            out[key] = value.tolist() if name == "crossings" else float(value)
        return out


_RECORD: tuple[tuple[str, str], ...] = (
    ("disk_margin", "disk"),
    ("disk_gain_margin_db", "disk_gain_db"),
    ("disk_phase_margin_deg", "disk_phase_deg"),
    ("disk_margin_freq_hz", "disk_freq_hz"),
    ("modulus_margin", "modulus"),
    ("modulus_margin_freq_hz", "modulus_freq_hz"),
    ("gain_margin_lower", "gain_lower"),
    ("gain_margin_upper", "gain_upper"),
    ("gain_margin_lower_freq_hz", "gain_lower_freq_hz"),
    ("gain_margin_upper_freq_hz", "gain_upper_freq_hz"),
    ("phase_margin_deg", "phase_deg"),
    ("phase_margin_freq_hz", "phase_freq_hz"),
    ("crossings_hz_deg", "crossings"),
    ("delay_margin_s", "delay_s"),
    ("delay_margin_samples", "delay_samples"),
)
"""The keys of :meth:`LoopMargins.record` (in order) and the attribute each one reads."""


def loop_margins(
    K: Any,
    plants: SampledPlants,
    *,
    delay: bool = True,
    response: tuple[np.ndarray, np.ndarray] | None = None,
) -> LoopMargins:
    """Every margin of every scenario of ``plants`` for the gain row ``K`` (module
    docstring; ``delay=False`` skips the delay margin, leaving it nan). ``response``:
    (w, L) of :func:`frequency_grid` and :func:`frequency_response` if already computed."""
    K = _gain(K)
    S, T = plants.size, plants.loop.dt
    model = _modal(K, plants)
    if response is None:
        w = frequency_grid(plants)
        L = frequency_response(K, plants, w)
    else:
        w, L = response
    modulus, w_mod = _refined_min(model, w, np.abs(1 + L), lambda x: np.abs(1 + x))
    disk, w_disk = _refined_min(model, w, _disk(L), _disk)
    # |L| = 1 crossings: the phase margins
    cs, cw = _roots(model, w, np.abs(L) - 1, lambda x: np.abs(x) - 1)
    pm = np.remainder(np.angle(model(cw[:, None], cs)[:, 0], deg=True), 360) - 180
    crossings = [np.column_stack([cw[cs == i] / (2 * np.pi), pm[cs == i]]) for i in range(S)]
    phase, w_ph = np.full(S, np.inf), np.full(S, np.nan)
    for i, c in enumerate(crossings):
        if c.size:
            j = int(np.argmin(np.abs(c[:, 1])))
            phase[i], w_ph[i] = c[j, 1], c[j, 0] * 2 * np.pi
    # -180 deg crossings (Im L = 0 with Re L < 0), and the Nyquist frequency where L is real
    ps, pw = _roots(model, w, L.imag, lambda x: x.imag)
    Lp = model(pw[:, None], ps)[:, 0]
    keep = Lp.real < 0
    ps, pw, Lp = ps[keep], pw[keep], Lp[keep]
    wN = np.full(S, np.pi / T)
    LN = model(wN[:, None])[:, 0]
    ps = np.concatenate([ps, np.nonzero(LN.real < 0)[0]])
    pw = np.concatenate([pw, wN[LN.real < 0]])
    k = np.concatenate([1 / np.abs(Lp), 1 / np.abs(LN[LN.real < 0])])
    lower, upper = np.zeros(S), np.full(S, np.inf)
    w_lo, w_up = np.full(S, np.nan), np.full(S, np.nan)
    for s_, w_, k_ in zip(ps, pw, k, strict=True):
        if k_ < 1 and k_ > lower[s_]:
            lower[s_], w_lo[s_] = k_, w_
        elif k_ >= 1 and k_ < upper[s_]:
            upper[s_], w_up[s_] = k_, w_
    stable = closed_loop_radius(K, plants) < 1
    delay_s = delay_margin(K, plants) if delay else np.full(S, np.nan)
    bad = ~stable
    disk[bad], phase[bad], lower[bad], upper[bad] = 0.0, 0.0, 1.0, 1.0
    hz = 1 / (2 * np.pi)
    return LoopMargins(
        stable=stable,
        disk=disk,
        disk_freq_hz=w_disk * hz,
        modulus=modulus,
        modulus_freq_hz=w_mod * hz,
        gain_lower=lower,
        gain_upper=upper,
        gain_lower_freq_hz=w_lo * hz,
        gain_upper_freq_hz=w_up * hz,
        phase_deg=phase,
        phase_freq_hz=w_ph * hz,
        crossings=crossings,
        delay_s=delay_s,
        dt=T,
    )


# --------------------------------------------------------------------------- delay margin
class _DelayedLoop:
    """The closed loop with an extra input delay, for any delay per scenario (module
    docstring): x_(k+1) = Phi x_k + B1 V_(k-n-1) + B0 V_(k-n) with n = d0 + floor(tau),
    f = tau - floor(tau), B0 = int_0^((1-f)T) e^(As) ds B and
    B1 = e^(A(1-f)T) int_0^(fT) e^(As) ds B: exact for the delayed ZOH input. B0 and B1
    come from one eigen-decomposition of the continuous A per scenario."""

    def __init__(self, K: np.ndarray, plants: SampledPlants) -> None:
        self.nx = nx = 2 * plants.loop.n_modes + 2
        self.d0, self.T = plants.loop.delay_samples, plants.loop.dt
        memo = plants_memo(plants)
        if "delayed" not in memo:  # K-independent: kept for the next gain row
            A, B = continuous_plants(plants.scenarios, plants.loop)
            lam, V = np.linalg.eig(A)
            g = np.linalg.solve(V, B[:, :, None].astype(complex))[:, :, 0]
            F = plants.F[:, : nx + 4, : nx + 4].copy()
            F[:, :nx, nx:] = 0.0  # the plant sees only the delayed voltages
            memo["delayed"] = frozen(lam, V, g, F)
        self.lam, self.V, self.g, self.F = memo["delayed"]
        self.H = np.einsum("j,sjm->sm", K, plants.Ce[:, :, : nx + 4])

    def _phi(self, rows: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(e^(lambda s) - 1) / lambda per eigenvalue (s where lambda = 0)."""
        x = self.lam[rows] * s[:, None]
        small = np.abs(x) < 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(small, 1 + x / 2, np.expm1(x) / np.where(small, 1, x))
        return r * s[:, None]

    def matrices(self, rows: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Closed-loop matrices of scenarios ``rows`` with extra delays ``tau`` [samples],
        state [x, the filters, V_(k-1) .. V_(k-n_max-1)] (the buffer beyond a scenario's
        own n only adds eigenvalues at 0)."""
        nx, T = self.nx, self.T
        n = self.d0 + np.floor(tau).astype(int)
        f = tau - np.floor(tau)
        lam, V, g = self.lam[rows], self.V[rows], self.g[rows]
        c0 = self._phi(rows, (1 - f) * T)
        c1 = np.exp(lam * ((1 - f) * T)[:, None]) * self._phi(rows, f * T)
        B0 = np.einsum("sij,sj->si", V, c0 * g).real
        B1 = np.einsum("sij,sj->si", V, c1 * g).real
        S, nb = rows.size, int(n.max()) + 1
        N = nx + 4 + nb
        M = np.zeros((S, N, N))
        M[:, : nx + 4, : nx + 4] = self.F[rows]
        H = self.H[rows]
        s = np.arange(S)
        now = n == 0
        M[now, :nx, : nx + 4] += B0[now, :, None] * H[now, None, :]
        M[s[~now], :nx, nx + 3 + n[~now]] += B0[~now]
        M[s, :nx, nx + 4 + n] += B1
        M[:, nx + 4, : nx + 4] = H
        M[:, nx + 5 :, nx + 4 : N - 1] += np.eye(nb - 1)
        return M

    def stable(self, rows: np.ndarray, tau: np.ndarray) -> np.ndarray:
        M = self.matrices(rows, tau)
        return np.max(np.abs(np.linalg.eigvals(M)), axis=1) < 1


def delayed_loop_matrices(K: Any, plants: SampledPlants, tau_samples: Any) -> np.ndarray:
    """The closed-loop matrices with an extra input delay of ``tau_samples`` loop periods
    (a number or one per scenario), (S, N, N); their spectral radius < 1 is stability."""
    tau = np.broadcast_to(np.asarray(tau_samples, dtype=float), (plants.size,))
    return _DelayedLoop(_gain(K), plants).matrices(np.arange(plants.size), tau)


def delay_margin(K: Any, plants: SampledPlants) -> np.ndarray:
    """Exact delay margin of every scenario [s]: the largest extra input delay for which
    the loop stays stable (0 when it is unstable without; inf when stable up to
    :data:`DELAY_MAX_SAMPLES`). Scan by :data:`DELAY_STEP`, then 12 bisections (to 1e-4 samples)."""
    loop = _DelayedLoop(_gain(K), plants)
    S = plants.size
    every = np.arange(S)
    stable0 = loop.stable(every, np.zeros(S))
    lo, hi = np.zeros(S), np.where(stable0, np.inf, 0.0)
    active, tau = stable0.copy(), 0.0
    while active.any() and tau < DELAY_MAX_SAMPLES:
        tau += DELAY_STEP
        idx = np.nonzero(active)[0]
        ok = loop.stable(idx, np.full(idx.size, tau))
        lo[idx[ok]] = tau
        hi[idx[~ok]] = tau
        active[idx[~ok]] = False
    out = np.where(stable0, np.inf, 0.0)
    idx = np.nonzero(stable0 & np.isfinite(hi))[0]
    if idx.size:
        a, b = lo[idx], hi[idx]
        for _ in range(12):
            m = (a + b) / 2
            ok = loop.stable(idx, m)
            a, b = np.where(ok, m, a), np.where(ok, b, m)
        out[idx] = a
    return out * plants.loop.dt
