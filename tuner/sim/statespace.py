"""The closed loop as a python-control ``StateSpace`` (optional dependency ``control``).

:func:`to_statespace` hands the linear part of either closed loop to python-control, for
its Bode plots, margins, ``step_info``, ``forced_response`` and so on:

- ``model="design"``: continuous time, the one-mode design model (32) linearised
  (:func:`plant.design_model.linearise`, exact: the model is linear) with V = K . e;
- ``model="sampled"``: discrete time at the loop period, the loop that runs
  (:mod:`tuner.sim.sampled_loop`: the N-mode plant with ZOH, the derivative filters, alpha
  from the gauge), from the same matrices F, G, Ce as its spectral-radius check.

Neither has the voltage clamp: both are exact only while |V| <= V_max (small steps). The
input is the set-point theta_d [rad]; the outputs are named (``tip``, ``alpha``, ``theta``,
``V``, and for the sampled loop ``alpha_read``).

With ``open_at="input"`` it returns instead the loop transfer L broken at the plant input
(the applied voltage), so that the closed loop is ``feedback(L, 1)`` = L / (1 + L) and
``control.disk_margins`` / ``stability_margins`` apply (docs/margins.md).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from plant.design_model import STATE_NAMES, linearise
from plant.errors import ConfigError
from plant.parameters import FlexibleLinkParams
from plant.uncertainty import Scenario
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import LoadedGains
from tuner.control.linear_law import LinearLaw, check_friction
from tuner.sim.sampled_loop import (
    LoopModel,
    closed_loop_matrices,
    discretise,
    nominal_scenario,
    open_loop_matrices,
)

if TYPE_CHECKING:
    import control

__all__ = [
    "DESIGN_OUTPUTS",
    "OPEN_AT",
    "SAMPLED_OUTPUTS",
    "STATESPACE_MODELS",
    "to_statespace",
]

STATESPACE_MODELS: tuple[str, ...] = ("design", "sampled")
"""The loops :func:`to_statespace` builds.

``"design"``: continuous time, the one-mode design model (32), linearised
(:func:`plant.design_model.linearise`), closed with V = K . e, e = x - [0, theta_d, 0, 0];
states ``alpha, theta, alpha_dot, theta_dot``. ``"sampled"``: discrete time, ``dt`` = the
loop period, the loop that runs (:mod:`tuner.sim.sampled_loop`): N-mode plant with ZOH,
derivative filters, alpha as the law reads it; its A is the matrix whose spectral radius
:func:`~tuner.sim.sampled_loop.spectral_radius` checks. States ``eta1..etaN`` (modal
coordinates [m]), ``theta`` [rad], their rates, the two filters' states (``theta_f1,
theta_f2, alpha_f1, alpha_f2``) and, with a delay, ``V_held`` [V]."""

OPEN_AT: tuple[str, ...] = ("input",)
"""Where :func:`to_statespace` can break the loop: ``input``, the applied voltage.

There it returns the open loop L, unsaturated, with the sign that makes the closed loop
1 / (1 + L): input ``u`` (the voltage entering the plant [V]), output ``-V`` (minus the
voltage the law commands [V]); the states are those of the closed loop.
``control.feedback(L, 1)`` has the closed loop's poles; ``control.disk_margins(L, omega)``
and ``control.stability_margins(L)`` give the margins of :mod:`tuner.sim.margins`
(docs/margins.md)."""

DESIGN_OUTPUTS: tuple[str, ...] = ("tip", "alpha", "theta", "V")
"""Outputs of the design loop: tip angle theta + alpha, alpha, theta [rad], commanded V [V]."""

SAMPLED_OUTPUTS: tuple[str, ...] = (*DESIGN_OUTPUTS, "alpha_read")
"""Outputs of the sampled loop: those of the design loop (alpha the true tip deflection),
then alpha as the law reads it (the gauge, or the tip angle) [rad]."""

INSTALL_HINT = "pip install 'cltune[control]'"


def _import_control() -> Any:
    try:
        import control
    except ImportError:
        raise ConfigError(
            f"to_statespace: needs python-control, which is not installed; {INSTALL_HINT}"
        ) from None
    return control


def _law_and_params(
    gains: Any, params: FlexibleLinkParams | None, friction: str | None
) -> tuple[np.ndarray, FlexibleLinkParams, LoadedGains | None]:
    """The gain row K, the plant parameters and the gains file (if ``gains`` is one)."""
    if params is not None and not isinstance(params, FlexibleLinkParams):
        raise ConfigError(f"params: expected FlexibleLinkParams, got {type(params).__name__}")
    if isinstance(gains, LoadedGains):
        if friction is not None and check_friction(friction) != gains.friction:
            raise ConfigError(
                f"friction: the gains file's K is for friction {gains.friction!r}, got "
                f"{friction!r}; omit friction or pass gains.gains (a CLGains) instead"
            )
        return gains.K, params or gains.params, gains
    if isinstance(gains, CLGains):
        p = params or FlexibleLinkParams()
        law = cl_law(gains, p, check_friction("compensate" if friction is None else friction))
        return law.K, p, None
    if isinstance(gains, LinearLaw):
        if friction is not None:
            raise ConfigError("friction: applies to CLGains only; a LinearLaw has its K")
        return gains.K, params or FlexibleLinkParams(), None
    raise ConfigError(
        f"gains: expected CLGains, LoadedGains (load_gains_file) or LinearLaw, "
        f"got {type(gains).__name__}"
    )


def _loop_of(loop: LoopModel | None, loaded: LoadedGains | None) -> LoopModel:
    """``loop``, else the gains file's recorded ``validation.loop``, else the defaults."""
    if loop is not None:
        if not isinstance(loop, LoopModel):
            raise ConfigError(f"loop: expected a LoopModel, got {type(loop).__name__}")
        return loop
    block = (loaded.validation or {}).get("loop") if loaded is not None else None
    if not block:
        return LoopModel()
    if not isinstance(block, dict):
        raise ConfigError(f"validation.loop: expected a table of loop settings, got {block!r}")
    try:
        return LoopModel(**block)
    except TypeError as exc:
        raise ConfigError(f"validation.loop: {exc}") from None
    except ConfigError as exc:
        raise ConfigError(f"validation.{exc}") from None


def to_statespace(
    gains: CLGains | LoadedGains | LinearLaw,
    params: FlexibleLinkParams | None = None,
    *,
    model: str = "design",
    friction: str | None = None,
    loop: LoopModel | None = None,
    scenario: Scenario | None = None,
    open_at: str | None = None,
) -> control.StateSpace:
    """The linear closed loop from the set-point theta_d to the tip angle, alpha, theta and V
    (or, with ``open_at="input"``, the loop transfer broken at the plant input).

    Without the voltage clamp: the system is the loop only while |V| <= V_max, e.g. for
    small steps (a 1 rad step of it is the response to theta_d = 1 rad with an unlimited
    amplifier). Its DC gain to ``tip`` and ``theta`` is 1, to ``alpha`` and ``V`` 0.
    Analyse one output at a time, e.g. ``control.step_info(sys["tip", "theta_d"], T=6.0,
    SettlingTimeThreshold=0.02)`` (docs/interop.md: python-control's settling has no hold
    rule and picks its own horizon unless given ``T``).

    Parameters
    ----------
    gains : CLGains, LoadedGains or LinearLaw
        The controller. A :class:`~tuner.control.cl_gains.CLGains` gives K through the CL
        law for ``params`` and ``friction``; a
        :class:`~tuner.control.gains_file.LoadedGains` (from
        :func:`~tuner.control.gains_file.load_gains_file`) gives its K as written, its
        nominal parameters and its recorded loop; a
        :class:`~tuner.control.linear_law.LinearLaw` (``lqr_law``, ``pfl_law``) its K.
    params : FlexibleLinkParams, optional
        The plant. Default: the gains file's nominal parameters, else Table 1. For CLGains
        the law is also computed for it; a gains file's K stays the file's.
    model : str
        ``"design"`` (continuous) or ``"sampled"`` (discrete, the loop that runs); the
        loops and their states: :data:`STATESPACE_MODELS`.
    friction : str, optional
        For CLGains: ``"compensate"`` (default) or ``"keep"``
        (:data:`~tuner.control.linear_law.FRICTION_MODES`). For a gains file it must be
        omitted or equal the file's.
    loop : LoopModel, optional
        The sampled loop's settings (``model="sampled"`` only). Default: the gains file's
        ``validation.loop`` block, else :class:`~tuner.sim.sampled_loop.LoopModel` ``()``
        (the defaults of the ``[loop]`` table: 3 modes, 1 kHz, 50 Hz filters, gauge).
    scenario : Scenario, optional
        The sampled loop's plant scenario (modal damping, gauge calibration). Default:
        :func:`~tuner.sim.sampled_loop.nominal_scenario` of ``params``; if given, its own
        parameters are the plant's (``params`` then only feeds the CL law).
    open_at : str, optional
        ``"input"``: return the open loop L broken at the applied voltage instead
        (:data:`OPEN_AT`).

    Returns
    -------
    control.StateSpace
        Input ``theta_d`` [rad]; outputs :data:`DESIGN_OUTPUTS` or :data:`SAMPLED_OUTPUTS`
        [rad, rad, rad, V(, rad)]; ``dt`` 0 (design) or 1 / rate_hz [s] (sampled). With
        ``open_at``: the SISO L, input ``u``, output ``-V``.

    Raises
    ------
    ConfigError
        A bad ``model``, ``gains``, ``params``, ``friction``, ``loop``, ``scenario`` or
        ``open_at``; a
        ``loop``/``scenario`` with ``model="design"``; python-control not installed
        (``pip install 'cltune[control]'``).
    """
    _check_choices(model, open_at)
    K, p, loaded = _law_and_params(gains, params, friction)
    _check_loop_arguments(model, loop, scenario)
    if model == "design":
        return _design(K, p, open_at)
    return _sampled(
        K, nominal_scenario(p) if scenario is None else scenario, _loop_of(loop, loaded), open_at
    )


def _check_choices(model: Any, open_at: Any) -> None:
    """Refuse a ``model`` or ``open_at`` that :func:`to_statespace` does not know."""
    if model not in STATESPACE_MODELS:
        raise ConfigError(
            f"model: expected one of {', '.join(map(repr, STATESPACE_MODELS))}, got {model!r}"
        )
    if open_at is not None and open_at not in OPEN_AT:
        raise ConfigError(
            f"open_at: expected one of {', '.join(map(repr, OPEN_AT))} or None, got {open_at!r}"
        )


def _check_loop_arguments(model: str, loop: Any, scenario: Any) -> None:
    """``loop`` and ``scenario`` belong to the sampled model; a scenario is a Scenario."""
    if model == "design" and (loop is not None or scenario is not None):
        raise ConfigError(
            "loop, scenario: apply to model='sampled' only (the design loop is continuous)"
        )
    if scenario is not None and not isinstance(scenario, Scenario):
        raise ConfigError(
            f"scenario: expected a plant.uncertainty.Scenario, got {type(scenario).__name__}"
        )


def _design(K: np.ndarray, params: FlexibleLinkParams, open_at: str | None) -> control.StateSpace:
    """xdot = (A + B K) x - B K_theta theta_d; y = [tip, alpha, theta, V] (or L = -K (sI -
    A)^-1 B, the loop broken at the input)."""
    ct = _import_control()
    A, B = linearise(params)
    b = B[:, 0]
    if open_at:
        return ct.ss(
            A,
            b[:, None],
            -K[None, :],
            [[0.0]],
            inputs=["u"],
            outputs=["-V"],
            states=list(STATE_NAMES),
            name="design_open_loop",
        )
    C = np.array([[1.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], K])
    D = np.array([[0.0], [0.0], [0.0], [-K[1]]])
    return ct.ss(
        A + np.outer(b, K),
        (-K[1] * b)[:, None],
        C,
        D,
        inputs=["theta_d"],
        outputs=list(DESIGN_OUTPUTS),
        states=list(STATE_NAMES),
        name="design_loop",
    )


def _sampled(
    K: np.ndarray, scenario: Scenario, loop: LoopModel, open_at: str | None
) -> control.StateSpace:
    """xi_(k+1) = A_cl xi_k - G K_theta theta_d, A_cl = F + G K^T Ce (the matrices of
    :mod:`tuner.sim.sampled_loop`); y_k from xi_k and theta_d (or L broken at the input,
    :func:`~tuner.sim.sampled_loop.open_loop_matrices`)."""
    ct = _import_control()
    plants = discretise([scenario], loop)
    A = closed_loop_matrices(K, plants)[0]
    G = plants.G[0]
    h = K @ plants.Ce[0]  # V_k = h xi_k - K_theta theta_d
    ca_, ct_, cm = plants.c_alpha[0], plants.c_theta[0], plants.c_meas[0]
    C = np.vstack([ca_ + ct_, ca_, ct_, h, cm])
    D = np.array([[0.0], [0.0], [0.0], [-K[1]], [0.0]])
    n = loop.n_modes
    states = [
        *(f"eta{i + 1}" for i in range(n)),
        "theta",
        *(f"eta{i + 1}_dot" for i in range(n)),
        "theta_dot",
        "theta_f1",
        "theta_f2",
        "alpha_f1",
        "alpha_f2",
        *(["V_held"] if loop.delay_samples else []),
    ]
    if len(states) != A.shape[0]:  # the layout of tuner.sim.sampled_loop.discretise
        raise AssertionError(f"sampled loop: {A.shape[0]} states, expected {len(states)}")
    if open_at:
        AL, BL, CL, DL = (a[0] for a in open_loop_matrices(K, plants))
        return ct.ss(
            AL,
            BL[:, None],
            CL[None, :],
            [[DL]],
            loop.dt,
            inputs=["u"],
            outputs=["-V"],
            states=states,
            name="sampled_open_loop",
        )
    return ct.ss(
        A,
        (-K[1] * G)[:, None],
        C,
        D,
        loop.dt,
        inputs=["theta_d"],
        outputs=list(SAMPLED_OUTPUTS),
        states=states,
        name="sampled_loop",
    )
