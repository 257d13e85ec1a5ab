"""Tests of the Rig protocol and its backends (plant/rig/).

:class:`FakeHIL` follows the documented ``quanser.hardware.HIL`` calls
(``HIL(card_type, card_identifier)``, ``read_encoder / read_analog / write_analog /
set_encoder_counts(channels, num_channels, buffer)``, ``close()``; channels uint32, encoder
buffer int32, analog buffers float64). Behind it sits a real-time :class:`SimulatedRig`, so
the Quanser backend and the runner (tests/test_runner.py imports this class) can be exercised
end to end, and faults (an error or a KeyboardInterrupt on a given call) can be injected.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import pytest

from plant.errors import ConfigError
from plant.hifi_sim import HifiSpec
from plant.parameters import INCH, FlexibleLinkParams
from plant.rig import (
    Measurement,
    QuanserRig,
    Rig,
    RigError,
    RigUnavailableError,
    SimulatedRig,
)
from plant.sensors import SensorSpec, gauge_volts_to_alpha

TABLE1 = FlexibleLinkParams()
Q = 2 * math.pi / 4096


class FakeHILError(Exception):
    """Stands in for quanser.hardware.HILError (which has get_error_message())."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self._message = message

    def get_error_message(self) -> str:
        return self._message


class FakeHIL:
    """A HIL board with a simulated SRV02 + flexible link behind it.

    Parameters
    ----------
    card_type, card_identifier : str
        As ``HIL(card_type, card_identifier)``.
    fail : dict, optional
        ``{"read_encoder": n}`` raises on the n-th call (1-based) of that method, a tuple of
        numbers on each of them, ``"all_after:n"`` on every call from the n-th on. The raised
        object is ``exc`` (default FakeHILError).
    exc : BaseException, optional
        What a failing call raises (e.g. KeyboardInterrupt()).
    plant : SimulatedRig, optional
        The rig behind the board (default: Table 1, real time, noise-free gauge).
    """

    def __init__(
        self,
        card_type: str,
        card_identifier: str,
        *,
        fail: dict | None = None,
        exc: BaseException | None = None,
        plant: SimulatedRig | None = None,
    ) -> None:
        self.card_type, self.card_identifier = card_type, card_identifier
        self.calls: list[tuple[str, tuple]] = []
        self.fail = fail or {}
        self.exc = exc
        self.count: dict[str, int] = {}
        self.writes: list[float] = []
        self.closed = False
        self.encoder_offset = 1234  # a board powers up with arbitrary counts
        self.plant = plant or SimulatedRig(
            TABLE1, spec=HifiSpec(sensors=SensorSpec(gauge_noise_V=0.0)), real_time=True
        )
        self.plant.open()

    def _check(self, name: str, channels: np.ndarray, num: int, buffer: np.ndarray, dtype) -> None:
        assert not self.closed, f"{name} after close"
        assert isinstance(channels, np.ndarray) and channels.dtype == np.uint32, channels
        assert num == channels.size
        assert isinstance(buffer, np.ndarray) and buffer.dtype == dtype, buffer
        assert buffer.size >= num
        self._call(name, (channels.tolist(), num))

    def _call(self, name: str, args: tuple = ()) -> None:
        """Record the call; raise if the ``fail`` rules say so."""
        assert not self.closed, f"{name} after close"
        n = self.count[name] = self.count.get(name, 0) + 1
        self.calls.append((name, args))
        rule = self.fail.get(name)
        hit = (
            rule == n
            or (isinstance(rule, tuple) and n in rule)
            or (isinstance(rule, str) and n >= int(rule.split(":")[1]))
        )
        if hit:
            raise self.exc if self.exc is not None else FakeHILError(f"-1234: {name} failed")

    def set_encoder_counts(self, channels, num_channels, buffer) -> None:
        self._check("set_encoder_counts", channels, num_channels, buffer, np.int32)
        self.encoder_offset = -self.plant.read().encoder_counts + int(buffer[0])

    def read_encoder(self, channels, num_channels, buffer) -> None:
        self._check("read_encoder", channels, num_channels, buffer, np.int32)
        buffer[0] = self.plant.read().encoder_counts + self.encoder_offset

    def read_analog(self, channels, num_channels, buffer) -> None:
        self._check("read_analog", channels, num_channels, buffer, np.float64)
        buffer[0] = self.plant.read().gauge_volts

    def write_analog(self, channels, num_channels, buffer) -> None:
        self._check("write_analog", channels, num_channels, buffer, np.float64)
        self.writes.append(float(buffer[0]))
        self.plant.write(float(buffer[0]))

    def close(self) -> None:
        self.closed = True
        self.plant.close()

    # The watchdog and the reader task (HIL reference, pages "Watchdog" and "Task IO"): the
    # watchdog never expires here (tests/test_quanser_rig.py models expiry); the task takes a
    # sample of the plant every period on the wall clock, the first a period after task_start,
    # and task_read blocks until the samples it asks for exist.
    def watchdog_set_analog_expiration_state(self, channels, num_channels, voltages) -> None:
        self._call("watchdog_set_analog_expiration_state", (list(channels), list(voltages)))

    def watchdog_start(self, timeout) -> None:
        self._call("watchdog_start", (timeout,))

    def watchdog_reload(self) -> bool:
        self._call("watchdog_reload")
        return True

    def watchdog_stop(self) -> None:
        self._call("watchdog_stop")

    def watchdog_clear(self) -> None:
        self._call("watchdog_clear")

    def task_create_reader(self, samples_in_buffer, ai, n_ai, enc, n_enc, *others) -> str:
        self._call("task_create_reader", (samples_in_buffer, list(ai), list(enc)))
        return "task"

    def task_start(self, task, clock, frequency, num_samples) -> None:
        self._call("task_start", (clock, frequency))
        self.task_period, self.task_t0, self.task_taken = 1.0 / frequency, time.perf_counter(), 0

    def task_read(self, task, num_samples, analog, encoder, digital, other) -> int:
        self._call("task_read", (num_samples,))
        due = self.task_t0 + (self.task_taken + num_samples) * self.task_period
        while time.perf_counter() < due:
            time.sleep(max(0.0, due - time.perf_counter() - 2e-4))
        for i in range(num_samples):
            m = self.plant.read()
            analog[i], encoder[i] = m.gauge_volts, m.encoder_counts + self.encoder_offset
        self.task_taken += num_samples
        return num_samples

    def task_stop(self, task) -> None:
        self._call("task_stop")

    def task_delete(self, task) -> None:
        self._call("task_delete")


def fake_factory(**kwargs):
    """A ``hil_factory`` that builds a FakeHIL with ``kwargs`` and remembers it."""
    made: list[FakeHIL] = []

    def factory(card_type: str, card_identifier: str) -> FakeHIL:
        card = FakeHIL(card_type, card_identifier, **kwargs)
        made.append(card)
        return card

    factory.made = made  # type: ignore[attr-defined]
    return factory


# --- SimulatedRig ---------------------------------------------------------------------------------


def test_simulated_rig_is_a_rig_and_a_context_manager():
    rig = SimulatedRig()
    assert isinstance(rig, Rig)
    with rig as r:
        assert r is rig
        m = r.read()
        assert isinstance(m, Measurement)
        assert (m.t, m.encoder_counts, m.theta, m.alpha) == (0.0, 0, 0.0, 0.0)
        r.write(1.0)
        assert r.applied_voltage == 1.0
    assert rig.applied_voltage == 0.0  # closing writes 0 V
    with pytest.raises(RigError, match="read: the simulated rig is not open"):
        rig.read()
    with pytest.raises(RigError, match="write: the simulated rig is not open"):
        rig.write(0.0)


def test_simulated_rig_readings_follow_appendix_a_and_the_encoder():
    rig = SimulatedRig(TABLE1, spec=HifiSpec(sensors=SensorSpec(gauge_noise_V=0.0)))
    rig.open()
    rig.write(2.0)
    rig.wait_until(0.15)
    m = rig.read()
    assert m.t == 0.15
    assert m.theta == pytest.approx(m.encoder_counts * Q, rel=1e-15)
    assert m.alpha == pytest.approx(0.0254 * m.gauge_volts / TABLE1.L_link, rel=1e-15)
    _, alpha_true, theta_true = rig.truth[-1]
    assert abs(m.theta - theta_true) <= Q / 2 + 1e-15
    lsb = 20.0 / 4096
    # The gauge reads root strain calibrated on mode 1, not the tip angle: the reading is
    # within an ADC step of the gauge-weighted modes, computed here from the modal state.
    n = rig.am.n_modes
    eta = rig.plant.x[:n]
    tip = np.array([2.0 * (-1) ** i for i in range(n)])  # Phi_i(1)
    b = np.array([1.8751040687119611, 4.6940911329741745, 7.854757438237612][:n])
    curvature_root = 2.0 * b**2  # Phi_i''(0), by hand from the mode shape
    alpha_gauge = float(np.sum(curvature_root / curvature_root[0] * tip[0] * eta)) / TABLE1.L_link
    assert abs(m.alpha - alpha_gauge) <= gauge_volts_to_alpha(lsb / 2, TABLE1.L_link) + 1e-15
    assert alpha_true == pytest.approx(float(tip @ eta) / TABLE1.L_link, rel=1e-12)
    assert abs(m.theta) > 0.05  # the hub moved under 2 V
    rig.close()


def test_gauge_only_reading_tip_angle_when_idealised():
    rig = SimulatedRig(
        TABLE1,
        spec=HifiSpec(gauge_position=None, sensors=SensorSpec(gauge_noise_V=0.0, adc_bits=None)),
    )
    rig.open()
    rig.write(2.0)
    rig.wait_until(0.15)
    m = rig.read()
    _, alpha_true, _ = rig.truth[-1]
    assert m.alpha == pytest.approx(alpha_true, rel=1e-12)
    rig.close()


def test_simulated_rig_clock_clamp_and_refusals():
    rig = SimulatedRig(max_output_V=5.0)
    rig.open()
    rig.wait_until(0.2)
    assert rig.now() == 0.2
    rig.wait_until(0.1)  # never backwards
    assert rig.now() == 0.2
    rig.write(12.0)
    assert rig.applied_voltage == 5.0
    with pytest.raises(RigError, match="refusing a non-finite voltage"):
        rig.write(math.nan)
    with pytest.raises(RigError, match="write: expected a voltage"):
        rig.write("1")  # type: ignore[arg-type]
    assert rig.applied_voltage == 5.0
    # At 0 V from rest nothing moves.
    rig.close()
    rig.open()
    rig.wait_until(1.0)
    assert rig.read().encoder_counts == 0


def test_simulated_rig_output_delay():
    spec = HifiSpec(sensors=SensorSpec.ideal())
    a = SimulatedRig(spec=spec)
    b = SimulatedRig(spec=spec, output_delay_s=0.01)
    for rig in (a, b):
        rig.open()
    a.wait_until(0.01)
    a.write(3.0)
    b.write(3.0)  # at t = 0, reaches the motor at t = 0.01
    for rig in (a, b):
        rig.wait_until(0.3)
    np.testing.assert_allclose(a.true_outputs(), b.true_outputs(), rtol=1e-12, atol=1e-15)


def test_simulated_rig_real_time_pacing():
    rig = SimulatedRig(real_time=True)
    rig.open()
    t0 = time.perf_counter()
    rig.wait_until(0.05)
    assert time.perf_counter() - t0 >= 0.05 - 1e-4
    rig.write(2.0)
    rig.wait_until(0.15)
    m = rig.read()
    assert m.t >= 0.15
    assert m.theta > 0.0
    rig.close()


def test_simulated_rig_errors():
    with pytest.raises(ConfigError, match="params: expected FlexibleLinkParams"):
        SimulatedRig({"K_st": 1.0})  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="spec: expected a HifiSpec"):
        SimulatedRig(spec=SensorSpec())  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="output_delay_s: must be finite and >= 0"):
        SimulatedRig(output_delay_s=-1.0)
    with pytest.raises(ConfigError, match="max_output_V: must be finite and > 0"):
        SimulatedRig(max_output_V=0.0)


# --- QuanserRig over a fake HIL ------------------------------------------------------------------


def test_quanser_rig_calls_the_hil_api_as_documented():
    factory = fake_factory()
    rig = QuanserRig(
        board_type="q8_usb",
        board_id="1",
        encoder_channel=2,
        gauge_channel=3,
        motor_channel=1,
        hil_factory=factory,
    )
    assert isinstance(rig, Rig)
    with rig:
        card = factory.made[0]
        assert (card.card_type, card.card_identifier) == ("q8_usb", "1")
        # open: 0 V first, then the encoder zeroed
        assert [c[0] for c in card.calls[:2]] == ["write_analog", "set_encoder_counts"]
        assert card.calls[0][1] == ([1], 1) and card.calls[1][1] == ([2], 1)
        assert card.writes == [0.0]
        rig.write(2.0)
        time.sleep(0.1)
        m = rig.read()
        assert card.calls[-2][1] == ([2], 1) and card.calls[-1][1] == ([3], 1)
        assert m.theta == pytest.approx(m.encoder_counts * Q, rel=1e-15)
        assert m.alpha == pytest.approx(0.0254 * m.gauge_volts / TABLE1.L_link, rel=1e-15)
        # The encoder was zeroed: the board's power-up offset does not show. (truth[-2] is
        # the plant at the read_encoder call; truth[-1] at read_analog, a little later.)
        _, _, theta_true = card.plant.truth[-2]
        assert abs(m.theta - theta_true) <= 2 * Q
        assert m.theta > 0.02
    assert card.closed
    assert card.writes[-1] == 0.0  # close writes 0 V before closing
    rig.close()  # idempotent


def test_quanser_rig_scaling_signs_gain_and_clamp():
    factory = fake_factory()
    rig = QuanserRig(
        hil_factory=factory,
        amplifier_gain=2.0,
        max_output_V=1.5,
        encoder_sign=-1,
        gauge_sign=-1,
        L_link=0.381,
        gauge_v_per_inch=2.0,
    )
    rig.open()
    card = factory.made[0]
    rig.write(2.0)
    assert card.writes[-1] == 1.0  # volts / amplifier gain
    rig.write(-10.0)
    assert card.writes[-1] == -1.5  # clamped to the board range
    rig.write(0.0)
    m = rig.read()
    assert m.theta == pytest.approx(-m.encoder_counts * Q)
    assert m.alpha == pytest.approx(-INCH * m.gauge_volts / (2.0 * 0.381))
    with pytest.raises(RigError, match="refusing a non-finite voltage"):
        rig.write(math.inf)
    rig.close()
    assert rig.describe()["amplifier_gain"] == 2.0


@pytest.mark.slow
def test_quanser_rig_errors_are_rig_errors():
    # read / write faults
    factory = fake_factory(fail={"read_encoder": 2})
    rig = QuanserRig(hil_factory=factory)
    rig.open()
    rig.read()
    with pytest.raises(RigError, match=r"quanser: read failed \(-1234: read_encoder failed"):
        rig.read()
    rig.close()
    factory = fake_factory(fail={"write_analog": 2})
    rig = QuanserRig(hil_factory=factory)
    rig.open()  # write #1 is the 0 V of open
    with pytest.raises(RigError, match="quanser: write failed"):
        rig.write(1.0)
    rig.close()
    assert factory.made[0].closed
    # setup fails after the board opened: it is closed again
    factory = fake_factory(fail={"set_encoder_counts": 1})
    rig = QuanserRig(hil_factory=factory)
    with pytest.raises(RigError, match="board opened but setup failed"):
        rig.open()
    assert factory.made[0].closed and not rig.is_open

    def no_board(card_type, card_identifier):
        raise FakeHILError("-1015: the board was not found")

    with pytest.raises(RigError, match=r"cannot open board 'q2_usb' id '0' \(-1015"):
        QuanserRig(hil_factory=no_board).open()
    with pytest.raises(RigError, match="read on a board that is not open"):
        QuanserRig(hil_factory=fake_factory()).read()
    # close reports a failing 0 V write but still closes
    factory = fake_factory(fail={"write_analog": 2})
    rig = QuanserRig(hil_factory=factory)
    rig.open()
    with pytest.raises(RigError, match=r"close failed \(writing 0 V"):
        rig.close()
    assert factory.made[0].closed


def test_quanser_rig_without_the_package_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "quanser", None)  # import quanser.hardware -> ImportError
    monkeypatch.setitem(sys.modules, "quanser.hardware", None)
    rig = QuanserRig()  # constructing is fine: the import is lazy
    with pytest.raises(RigUnavailableError, match="not on PyPI: install Quanser's QUARC or"):
        rig.open()
    assert not rig.is_open


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"board_type": ""}, "board_type: expected a non-empty string"),
        ({"board_id": 0}, "board_id: expected a non-empty string"),
        ({"encoder_channel": -1}, "encoder_channel: expected a whole number >= 0"),
        ({"gauge_channel": 1.0}, "gauge_channel: expected a whole number >= 0"),
        ({"encoder_sign": 2}, "encoder_sign: expected \\+1 or -1"),
        ({"amplifier_gain": 0.0}, "amplifier_gain: must be finite and > 0"),
        ({"L_link": math.nan}, "L_link: must be finite and > 0"),
        ({"counts_per_rev": 0}, "counts_per_rev: expected a whole number >= 1"),
    ],
)
def test_quanser_rig_config_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        QuanserRig(**kwargs)


def test_each_backend_lives_in_its_own_module_and_plant_rig_exports_them():
    """plant/rig/ is a package (issue 21): protocol, simulated and Quanser backends each in
    their module, the public names importable from plant.rig and from plant."""
    import plant
    import plant.rig as rig_pkg

    homes = {
        "Measurement": "plant.rig.base",
        "Rig": "plant.rig.base",
        "WallClock": "plant.rig.base",
        "SimulatedRig": "plant.rig.simulated",
        "QuanserRig": "plant.rig.quanser",
    }
    for name, module in homes.items():
        assert getattr(rig_pkg, name).__module__ == module
        assert name in rig_pkg.__all__
    for name in ("Measurement", "QuanserRig", "Rig", "RigError", "SimulatedRig"):
        assert getattr(plant, name) is getattr(rig_pkg, name)
    assert isinstance(SimulatedRig(), Rig) and isinstance(QuanserRig(), Rig)
