"""What the models predict for a logged rig experiment (drawn against the record in compare.png).

``step``: the sampled loop that runs (:func:`tuner.sim.sampled_loop.simulate_sampled`) with
:data:`PREDICTION_MODES` link modes, at the run's rate and with its derivative filters;
``pulse``: the design model driven open loop by the logged voltage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant.hifi_sim import HifiPlant
from plant.parameters import FlexibleLinkParams
from plant.sensors import FILTER_CUTOFF_RAD_S, FILTER_DAMPING
from tuner.control.gains_file import LoadedGains
from tuner.hardware.log import RigLog, law_from_header
from tuner.sim.metrics import METRIC_NAMES, StepMetrics, step_metrics_batch

__all__ = ["PREDICTION_MODES", "Prediction", "predict"]

PREDICTION_MODES = 3
"""Link modes of the sampled loop model that predicts a step run."""


@dataclass(frozen=True)
class Prediction:
    """A model's response for a logged experiment.

    Attributes
    ----------
    t : ndarray, (n,)
        Sample times [s].
    alpha, theta : ndarray, (n,)
        True tip deflection and hub angle [rad].
    v_cmd, v_applied : ndarray, (n,)
        Commanded (before the clamp) and applied voltage [V].
    theta_d : float or None
        Set-point [rad] (None for a pulse experiment).
    v_max : float
        Voltage limit [V].
    model : str
        What predicted it, for legends and reports (e.g. the :attr:`LoopModel.label
        <tuner.sim.sampled_loop.LoopModel.label>` of the sampled loop).
    short : str
        A short name of the model for legends, e.g. ``"sampled 3-mode loop"``.
    """

    t: np.ndarray
    alpha: np.ndarray
    theta: np.ndarray
    v_cmd: np.ndarray
    v_applied: np.ndarray
    theta_d: float | None
    v_max: float
    model: str = ""
    short: str = ""
    _metrics: StepMetrics | None = None

    @property
    def tip(self) -> np.ndarray:
        """Tip angle theta + alpha [rad]."""
        return self.theta + self.alpha

    def metrics(self) -> StepMetrics | None:
        """Step metrics of the prediction (None for a pulse experiment)."""
        return self._metrics


def predict(rlog: RigLog, loaded: LoadedGains | None = None) -> Prediction | None:
    """Model prediction of a logged experiment (nominal parameters of the header).

    ``step``: the sampled loop that runs (:func:`tuner.sim.sampled_loop.simulate_sampled`) of the
    logged law, alpha as the gauge reads it (what the log records), on the nominal
    scenario (:func:`tuner.sim.sampled_loop.nominal_scenario`: the gains file's parameters,
    1 % modal damping, calibrated gauge at the clamp) with
    :data:`PREDICTION_MODES` link modes, at the run's rate and with the run's derivative
    filters, over the planned duration. ``pulse``: the design model driven open loop by the
    logged V_applied (zero-order hold, exact). None when the log has fewer than 2 samples.

    Parameters
    ----------
    rlog : RigLog
        The log.
    loaded : LoadedGains, optional
        The gains file of the run (default: the parameters and law of the log's header).
    """
    if rlog.n_control < 2:
        return None
    if loaded is not None:
        params, K, v_max = loaded.params, loaded.K, loaded.voltage_limit_V
    else:
        params = FlexibleLinkParams.from_mapping(rlog.header.get("nominal_parameters", {}))
        K, v_max = law_from_header(rlog)
    if rlog.run.get("experiment", "step") == "step":
        return _predict_step(rlog, params, K, v_max)
    return _predict_pulse(rlog, params, v_max)


def _predict_step(
    rlog: RigLog, params: FlexibleLinkParams, K: np.ndarray, v_max: float
) -> Prediction:
    """The sampled :data:`PREDICTION_MODES`-mode loop of the run's rate and filters."""
    from tuner.sim.sampled_loop import LoopModel, discretise, nominal_scenario, simulate_sampled

    run = rlog.run
    theta_d = math.radians(float(run["theta_d_deg"]))
    loop = LoopModel(
        n_modes=PREDICTION_MODES,
        rate_hz=float(run.get("rate_hz", 1000.0)),
        filter_cutoff_hz=float(run.get("filter_cutoff_rad_s", FILTER_CUTOFF_RAD_S))
        / (2.0 * math.pi),
        filter_damping=float(run.get("filter_damping", FILTER_DAMPING)),
    )
    plants = discretise([nominal_scenario(params)], loop)
    rec = simulate_sampled(
        K, plants, theta_d=theta_d, duration=float(run["duration_s"]), v_max=v_max
    )
    # predict what the log will show: alpha as the calibrated gauge reads it (the log's
    # alpha and tip angle are the gauge's), not the true tip deflection
    row = step_metrics_batch(
        rec.t,
        rec.theta + rec.alpha_meas,
        theta_d,
        alpha=rec.alpha_meas,
        v_cmd=rec.v_cmd,
        v_max=v_max,
    )[0]
    return Prediction(
        t=rec.t,
        alpha=rec.alpha_meas[0],
        theta=rec.theta[0],
        v_cmd=rec.v_cmd[0],
        v_applied=np.clip(rec.v_cmd[0], -v_max, v_max),
        theta_d=theta_d,
        v_max=v_max,
        model=loop.label,
        short=f"sampled {loop.n_modes}-mode loop",
        _metrics=StepMetrics(**{k: float(v) for k, v in zip(METRIC_NAMES, row, strict=True)}),
    )


def _predict_pulse(rlog: RigLog, params: FlexibleLinkParams, v_max: float) -> Prediction:
    """The design model, open loop on the logged V_applied (zero-order hold, exact)."""
    t = rlog.column("t")
    v = rlog.column("V_applied")
    plant = HifiPlant.from_design(params)
    x = np.zeros((t.size, 4))
    for i in range(t.size - 1):
        x[i] = plant.outputs()
        plant.advance(t[i + 1] - t[i], v[i])
    x[-1] = plant.outputs()
    return Prediction(
        t=t,
        alpha=x[:, 0],
        theta=x[:, 1],
        v_cmd=v,
        v_applied=v,
        theta_d=None,
        v_max=v_max,
        model="design model (eqs. 28-33), open loop on the logged voltage",
        short="design model, same voltage",
    )
