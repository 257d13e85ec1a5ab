"""The Quanser backend's watchdog and hardware-timed sampling (plant/rig/quanser.py, QuanserRig).

:class:`FakeBoard` follows the ``quanser.hardware.HIL`` calls as Quanser's HIL Python
reference documents them (pages "Watchdog" and "Task IO"; QuanserRig.start_sampling lists
them) on a fake clock the test advances:

- a reader task (``task_create_reader`` / ``task_start`` / ``task_read`` / ``task_stop`` /
  ``task_delete``) takes one sample every period from ``task_start`` on; ``task_read`` blocks
  (advances the fake clock) until the samples it asks for exist, and raises
  ``QERR_BUFFER_OVERFLOW`` (error code -111) once more samples wait than the task buffer holds
  (the default ``ERROR_ON_OVERFLOW`` mode);
- the watchdog (``watchdog_set_analog_expiration_state`` / ``watchdog_start`` /
  ``watchdog_reload`` / ``watchdog_stop`` / ``watchdog_clear``) expires when it is not
  reloaded within its timeout: the analog outputs go to their expiration state and the board
  refuses writes until ``watchdog_clear``;
- the encoder counts a hub turning at :data:`COUNTS_PER_S`, and the gauge input reads the
  motor output (so a sample shows the voltage the amplifier had when it was taken).

The fake's calls are recorded in order (``calls``), so the tests check the order the HIL
reference gives, and any call can be made to fail.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant.errors import ConfigError
from plant.rig import Measurement, QuanserRig, RigError

PERIOD = 1e-3
TIMEOUT = 5e-3
BUFFER = 7  # ceil(TIMEOUT / PERIOD) + 2
MOTOR = 1
COUNTS_PER_S = 100_000.0
HIL_INFINITE = 0x7FFFFFFF
START_TIME = 50.0  # the fake clock's time at open; any value


class FakeHILError(Exception):
    """Stands in for quanser.hardware.HILError (error_code, get_error_message())."""

    def __init__(self, error_code: int, message: str) -> None:
        super().__init__(message)
        self.error_code = error_code
        self._message = f"{error_code}: {message}"

    def get_error_message(self) -> str:
        return self._message


class FakeClock:
    """Board and host time of the fake [s]; the test advances it."""

    def __init__(self) -> None:
        self.t = START_TIME

    def __call__(self) -> float:
        return self.t


class FakeTask:
    """A reader task's buffer on the fake board's clock."""

    def __init__(
        self, samples_in_buffer: int, analog: list[int], encoder: list[int], first_after: int
    ) -> None:
        self.samples_in_buffer = samples_in_buffer
        self.first_after = first_after  # periods from task_start to the first sample
        self.analog, self.encoder = analog, encoder
        self.started_at: float | None = None
        self.period = math.nan
        self.produced = 0  # samples taken so far
        self.consumed = 0  # samples task_read returned
        self.samples: list[tuple[int, float]] = []  # (encoder counts, gauge volts) by index
        self.deleted = False

    def sample_time(self, j: int) -> float:
        assert self.started_at is not None
        return self.started_at + (j + self.first_after) * self.period


class FakeBoard:
    """A HIL board with a watchdog and hardware-timed reader tasks on a fake clock.

    Parameters
    ----------
    clock : FakeClock
        The board's time (also the rig's host clock in these tests).
    fail : dict, optional
        ``{"task_stop": n}``: the n-th call (1-based) of that method raises a FakeHILError.
    no_watchdog : bool
        The board cannot set an analog expiration state (like most cards, says the HIL
        reference): ``watchdog_set_analog_expiration_state`` raises error -591.
    first_sample_after : int
        Periods from ``task_start`` to a task's first sample, 0 or 1 (the HIL reference does
        not say which).
    """

    def __init__(
        self,
        clock: FakeClock,
        *,
        fail: dict | None = None,
        no_watchdog: bool = False,
        first_sample_after: int = 0,
    ) -> None:
        self.clock = clock
        self.first_sample_after = first_sample_after
        self.fail = fail or {}
        self.no_watchdog = no_watchdog
        self.calls: list[tuple] = []  # (name, *arguments)
        self.count: dict[str, int] = {}
        self.history: list[tuple[float, float]] = [(-math.inf, 0.0)]  # (time, motor volts)
        self.expiration: dict[int, float] = {}
        self.wd_timeout: float | None = None
        self.wd_deadline = math.inf
        self.wd_expired = False
        self.tasks: list[FakeTask] = []
        self.encoder_offset = 1234  # a board powers up with arbitrary counts
        self.closed = False

    # --- the fake's own helpers ----------------------------------------------------------
    def advance(self, seconds: float) -> None:
        """Let time pass on the board (the process computes, sleeps or is dead)."""
        self.clock.t += seconds
        self._sync()

    @property
    def motor_volts(self) -> float:
        """The motor output right now."""
        self._sync()
        return self.history[-1][1]

    def volts_at(self, t: float) -> float:
        return [v for (ti, v) in self.history if ti <= t][-1]

    def counts_at(self, t: float) -> int:
        return round(COUNTS_PER_S * t) + self.encoder_offset

    def names(self) -> list[str]:
        return [call[0] for call in self.calls]

    def _call(self, name: str, *args) -> None:
        assert not self.closed, f"{name} after close"
        self._sync()
        n = self.count[name] = self.count.get(name, 0) + 1
        self.calls.append((name, *args))
        if self.fail.get(name) == n:
            raise FakeHILError(-1234, f"{name} failed")

    def _sync(self) -> None:
        """Expire the watchdog and take the samples due by now, in time order."""
        now = self.clock.t
        if self.wd_timeout is not None and not self.wd_expired and self.wd_deadline <= now:
            self.wd_expired = True
            for volts in self.expiration.values():  # one motor channel in these tests
                self.history.append((self.wd_deadline, volts))
        for task in self.tasks:
            while task.started_at is not None and task.sample_time(task.produced) <= now:
                tj = task.sample_time(task.produced)
                task.samples.append((self.counts_at(tj), self.volts_at(tj)))
                task.produced += 1

    @staticmethod
    def _channels(channels, num) -> list[int]:
        assert isinstance(channels, np.ndarray) and channels.dtype == np.uint32, channels
        assert num == channels.size
        return channels.tolist()

    # --- immediate I/O --------------------------------------------------------------------
    def set_encoder_counts(self, channels, num_channels, buffer) -> None:
        self._call("set_encoder_counts", self._channels(channels, num_channels))
        assert buffer.dtype == np.int32
        self.encoder_offset = int(buffer[0]) - round(COUNTS_PER_S * self.clock.t)

    def read_encoder(self, channels, num_channels, buffer) -> None:
        self._call("read_encoder", self._channels(channels, num_channels))
        buffer[0] = self.counts_at(self.clock.t)

    def read_analog(self, channels, num_channels, buffer) -> None:
        self._call("read_analog", self._channels(channels, num_channels))
        buffer[0] = self.motor_volts

    def write_analog(self, channels, num_channels, buffer) -> None:
        self._call("write_analog", self._channels(channels, num_channels), float(buffer[0]))
        assert buffer.dtype == np.float64
        if self.wd_expired:
            raise FakeHILError(-1100, "the watchdog expired; the outputs are protected")
        self.history.append((self.clock.t, float(buffer[0])))

    def close(self) -> None:
        self._call("close")
        self.closed = True

    # --- watchdog ---------------------------------------------------------------------------
    def watchdog_set_analog_expiration_state(self, channels, num_channels, voltages) -> None:
        chans = self._channels(channels, num_channels)
        self._call("watchdog_set_analog_expiration_state", chans, [float(v) for v in voltages])
        if self.no_watchdog:
            raise FakeHILError(-591, "hil_watchdog_set_analog_expiration_state not supported")
        assert self.wd_timeout is None, "expiration states must be set before watchdog_start"
        assert voltages.dtype == np.float64 and voltages.size == num_channels
        self.expiration.update(zip(chans, map(float, voltages), strict=True))

    def watchdog_start(self, timeout) -> None:
        self._call("watchdog_start", timeout)
        assert self.expiration, "watchdog_start before any expiration state"
        self.wd_timeout = float(timeout)
        self.wd_deadline = self.clock.t + self.wd_timeout

    def watchdog_reload(self) -> bool:
        self._call("watchdog_reload")
        if self.wd_expired:
            return False
        assert self.wd_timeout is not None
        self.wd_deadline = self.clock.t + self.wd_timeout
        return True

    def watchdog_stop(self) -> None:
        self._call("watchdog_stop")
        self.wd_timeout, self.wd_deadline = None, math.inf  # an expired state stays

    def watchdog_clear(self) -> None:
        self._call("watchdog_clear")
        self.wd_expired = False

    # --- tasks ------------------------------------------------------------------------------
    def task_create_reader(self, samples_in_buffer, ai, n_ai, enc, n_enc, di, n_di, oi, n_oi):
        self._call("task_create_reader", samples_in_buffer, ai.tolist(), enc.tolist())
        assert (di, n_di, oi, n_oi) == (None, 0, None, 0)
        task = FakeTask(
            samples_in_buffer,
            self._channels(ai, n_ai),
            self._channels(enc, n_enc),
            self.first_sample_after,
        )
        self.tasks.append(task)
        return task

    def task_start(self, task, clock, frequency, num_samples) -> None:
        self._call("task_start", clock, frequency, num_samples)
        task.started_at, task.period = self.clock.t, 1.0 / frequency

    def task_read(self, task, num_samples, analog, encoder, digital, other) -> int:
        self._call("task_read", num_samples)
        assert digital is None and other is None
        assert analog.dtype == np.float64 and analog.size >= num_samples * len(task.analog)
        assert encoder.dtype == np.int32 and encoder.size >= num_samples * len(task.encoder)
        assert not task.deleted and task.started_at is not None
        if task.produced - task.consumed > task.samples_in_buffer:
            raise FakeHILError(-111, "the buffer has overflowed")
        last = task.consumed + num_samples - 1
        if last >= task.produced:  # block until the last sample asked for is taken
            self.advance(task.sample_time(last) - self.clock.t)
        for i in range(num_samples):
            encoder[i], analog[i] = task.samples[task.consumed + i]
        task.consumed += num_samples
        return num_samples

    def task_stop(self, task) -> None:
        self._call("task_stop")
        self._sync()
        task.started_at = None

    def task_delete(self, task) -> None:
        self._call("task_delete")
        task.deleted = True


CLOSE_STEPS = [
    "write_analog",
    "task_stop",
    "task_delete",
    "watchdog_stop",
    "watchdog_clear",
    "write_analog",
    "close",
]
"""The board calls of QuanserRig.close, in order: 0 V, end the task and the watchdog, 0 V."""


def make_rig(**fake) -> tuple[QuanserRig, FakeBoard]:
    """A QuanserRig on a FakeBoard whose clock is also the rig's host clock."""
    clock = FakeClock()
    boards: list[FakeBoard] = []

    def factory(card_type: str, card_identifier: str) -> FakeBoard:
        boards.append(FakeBoard(clock, **fake))
        return boards[-1]

    rig = QuanserRig(motor_channel=MOTOR, gauge_channel=2, hil_factory=factory, host_clock=clock)
    rig.open()
    return rig, boards[0]


def started(**fake) -> tuple[QuanserRig, FakeBoard]:
    rig, board = make_rig(**fake)
    rig.start_sampling(PERIOD, TIMEOUT)
    return rig, board


def step(rig: QuanserRig, board: FakeBoard, volts: float, compute_s: float) -> Measurement:
    """One loop iteration: read, compute for compute_s, write."""
    m = rig.read()
    board.advance(compute_s)
    rig.write(volts)
    return m


def sample_counts(board: FakeBoard, k: int) -> int:
    return board.counts_at(board.tasks[0].sample_time(k))


# --- the call order and the samples ------------------------------------------------------------


def test_open_start_read_write_close_call_the_hil_in_the_documented_order():
    rig, board = make_rig()
    assert not rig.hardware_timed
    assert board.names() == ["write_analog", "set_encoder_counts"]  # open: 0 V, encoder zeroed
    rig.start_sampling(PERIOD, TIMEOUT)
    assert rig.hardware_timed
    # As the HIL reference's watchdog example: expiration state, task, watchdog, task start.
    assert board.calls[2:] == [
        ("watchdog_set_analog_expiration_state", [MOTOR], [0.0]),
        ("task_create_reader", BUFFER, [2], [0]),
        ("watchdog_start", TIMEOUT),
        ("task_start", 0, 1000.0, HIL_INFINITE),  # Clock.HARDWARE_CLOCK_0, 1 kHz, INFINITE
    ]
    ms = [step(rig, board, 1.5, 0.2 * PERIOD) for _ in range(5)]
    t0 = board.clock.t
    rig.wait_until(100.0)  # a no-op: the next read blocks instead
    assert board.clock.t == t0
    assert board.names()[6:21] == ["task_read", "watchdog_reload", "write_analog"] * 5
    assert [m.t for m in ms] == [k * PERIOD for k in range(5)]
    assert [m.overruns for m in ms] == [0] * 5
    # Each reading is the board's sample k: the counts at its time, zeroed at open.
    assert [m.encoder_counts for m in ms] == [sample_counts(board, k) for k in range(5)]
    assert ms[0].encoder_counts == 0  # sample 0 was taken when the encoder was zeroed
    assert [m.gauge_volts for m in ms] == [0.0, 1.5, 1.5, 1.5, 1.5]  # sample 0 before a write
    header = rig.describe()
    assert header["hardware_timed"] is True
    assert header["sample_clock"] == "HARDWARE_CLOCK_0"
    assert header["watchdog_timeout_s"] == TIMEOUT and header["sample_period_s"] == PERIOD
    assert header["task_buffer_samples"] == BUFFER
    n = len(board.calls)
    rig.close()
    assert board.calls[n:] == [
        ("write_analog", [MOTOR], 0.0),
        ("task_stop",),
        ("task_delete",),
        ("watchdog_stop",),
        ("watchdog_clear",),
        ("write_analog", [MOTOR], 0.0),
        ("close",),
    ]
    assert board.closed and board.motor_volts == 0.0
    assert not rig.hardware_timed and not rig.describe()["hardware_timed"]
    rig.close()  # idempotent


def test_software_paced_read_is_unchanged_without_start_sampling():
    rig, board = make_rig()
    rig.write(2.0)
    board.advance(0.01)
    m = rig.read()
    assert board.names()[-2:] == ["read_encoder", "read_analog"]
    assert m.overruns == 0 and m.gauge_volts == 2.0
    assert m.encoder_counts == round(COUNTS_PER_S * 0.01)  # the hub turned 10 ms since open
    assert "watchdog_reload" not in board.names()
    header = rig.describe()
    assert header["hardware_timed"] is False and header["watchdog_timeout_s"] is None
    rig.close()
    assert board.names()[-2:] == ["write_analog", "close"]


def test_a_late_loop_gets_the_newest_sample_and_the_count_of_skipped_ones():
    rig, board = started()
    for _ in range(3):
        step(rig, board, 1.0, 0.3 * PERIOD)  # on time: samples 0, 1, 2
    m = rig.read()
    assert (m.t, m.overruns) == (3 * PERIOD, 0)
    board.advance(2.5 * PERIOD)  # late: samples 4 and 5 are waiting at the next read
    rig.write(1.0)
    m = rig.read()
    assert m.t == 5 * PERIOD and m.overruns == 1  # sample 4 skipped
    assert m.encoder_counts == sample_counts(board, 5)
    assert board.calls[-1] == ("task_read", 2)  # both in one call, the newest kept
    board.advance(0.5 * PERIOD)  # half a period late: the waiting sample is the newest
    rig.write(1.0)
    board.advance(0.6 * PERIOD)
    m = rig.read()
    assert (m.t, m.overruns) == (6 * PERIOD, 0)
    rig.write(1.0)
    m = rig.read()  # back on time: blocks until sample 7
    assert (m.t, m.overruns) == (7 * PERIOD, 0)
    assert board.clock.t == board.tasks[0].sample_time(7)
    rig.close()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 3.5), min_size=1, max_size=30), st.sampled_from([0, 1]))
def test_every_sample_is_used_or_counted_whatever_the_delays(delays, first_sample_after):
    """Loop iterations that compute for delays[i] periods: time stamps stay on the board's
    grid, nothing is lost uncounted, and a reading is never more than 1.25 periods stale,
    whether the task takes its first sample at task_start or a period later."""
    rig, board = started(first_sample_after=first_sample_after)
    task = board.tasks[0]
    previous = -1
    for delay in delays:
        called = board.clock.t
        m = rig.read()
        k = round(m.t / PERIOD)
        assert m.t == k * PERIOD
        assert k - previous - 1 == m.overruns >= 0
        assert task.sample_time(k) <= board.clock.t  # a sample that exists
        assert task.sample_time(k) >= called - 1.25 * PERIOD - 1e-12
        assert m.encoder_counts == sample_counts(board, k)
        previous = k
        board.advance(delay * PERIOD)
        rig.write(0.5)  # within the watchdog timeout: <= 3.5 + 1 periods since the last
    assert board.motor_volts == 0.5 and not board.wd_expired
    rig.close()


def test_a_loop_later_than_the_watchdog_timeout_reads_then_finds_the_motor_cut():
    rig, board = started()
    step(rig, board, 1.0, 0.1 * PERIOD)
    board.advance(6.3 * PERIOD)  # > TIMEOUT, < the task buffer: samples 1 to 6 wait
    m = rig.read()
    assert (m.t, m.overruns) == (6 * PERIOD, 5)
    assert m.gauge_volts == 0.0  # the newest sample already saw the watchdog's 0 V
    with pytest.raises(RigError, match="watchdog expired"):
        rig.write(1.0)
    rig.close()
    assert board.closed and board.motor_volts == 0.0


def test_a_loop_later_than_the_task_buffer_is_a_rig_error():
    rig, board = started()
    step(rig, board, 1.0, 0.1 * PERIOD)
    board.advance((BUFFER + 2) * PERIOD)
    with pytest.raises(
        RigError, match=r"buffer overflowed: the loop fell more than 7 samples \(0.007 s\) behind"
    ):
        rig.read()
    assert board.wd_expired and board.motor_volts == 0.0  # the watchdog had cut the motor
    rig.close()
    assert board.closed and board.motor_volts == 0.0


# --- the watchdog -----------------------------------------------------------------------------


def test_the_watchdog_cuts_the_motor_when_writes_stop():
    rig, board = started()
    for _ in range(4):
        step(rig, board, 2.0, 0.2 * PERIOD)
    last_write = board.clock.t
    # The process dies here (kill -9): no more reads, writes or close.
    board.advance(TIMEOUT - 1e-6)
    assert board.motor_volts == 2.0  # not before the timeout
    board.advance(2e-6)
    assert board.motor_volts == 0.0
    assert board.history[-1] == (last_write + TIMEOUT, 0.0)
    # The samples taken after the expiry see 0 V at the motor.
    board.advance(3 * PERIOD)
    task = board.tasks[0]
    volts = [v for j, (_, v) in enumerate(task.samples) if task.sample_time(j) > last_write]
    assert volts[0] == 2.0 and volts[-1] == 0.0
    # A process that comes back is refused; nothing reaches the board.
    writes = board.count["write_analog"]
    with pytest.raises(RigError, match=r"watchdog expired \(no write within 0.005 s\)"):
        rig.write(1.0)
    assert board.count["write_analog"] == writes and board.motor_volts == 0.0
    # close: the first 0 V write is refused by the expired board, the one after
    # watchdog_clear succeeds, so close reports no error.
    rig.close()
    assert board.names()[-6:] == CLOSE_STEPS[1:]
    assert board.closed and board.motor_volts == 0.0


def test_writes_keep_the_watchdog_alive():
    rig, board = started()
    for _ in range(40):  # 40 periods, far longer than the timeout
        step(rig, board, 1.0, 0.9 * PERIOD)
    assert not board.wd_expired and board.motor_volts == 1.0
    assert board.count["watchdog_reload"] == 40
    rig.close()


# --- close and start_sampling failures --------------------------------------------------------


@pytest.mark.parametrize(
    ("failing", "what"),
    [
        ("task_stop", "stopping the sampling task"),
        ("task_delete", "deleting the sampling task"),
        ("watchdog_stop", "stopping the watchdog"),
        ("watchdog_clear", "clearing the watchdog"),
    ],
)
def test_close_attempts_every_step_when_one_fails(failing, what):
    rig, board = started(fail={failing: 1})
    step(rig, board, 3.0, 0.1 * PERIOD)
    with pytest.raises(
        RigError, match=rf"quanser: close failed \({what}: -1234: {failing} failed\)"
    ):
        rig.close()
    assert board.names()[-7:] == CLOSE_STEPS
    assert board.closed and board.motor_volts == 0.0
    assert not rig.is_open
    rig.close()  # nothing left to do


def test_close_reports_every_failure_in_one_error():
    rig, board = started(fail={"task_stop": 1, "watchdog_stop": 1, "close": 1})
    with pytest.raises(RigError) as caught:
        rig.close()
    message = str(caught.value)
    assert message.count(";") == 2
    for what in ("stopping the sampling task", "stopping the watchdog", "closing"):
        assert what in message
    assert board.names()[-7:] == CLOSE_STEPS
    assert board.motor_volts == 0.0


@pytest.mark.parametrize(
    ("fake", "failing", "message", "undo"),
    [
        (
            {"no_watchdog": True},
            "watchdog_set_analog_expiration_state",
            r"setting the watchdog's 0 V expiration state on the motor channel failed \(-591",
            [],
        ),
        (
            {"fail": {"task_create_reader": 1}},
            "task_create_reader",
            r"creating the hardware-timed reader task failed \(-1234",
            [],
        ),
        (
            {"fail": {"watchdog_start": 1}},
            "watchdog_start",
            r"starting the watchdog failed \(-1234",
            ["task_delete"],
        ),
        (
            {"fail": {"task_start": 1}},
            "task_start",
            r"starting the reader task on HARDWARE_CLOCK_0 failed \(-1234",
            ["task_delete", "watchdog_stop", "watchdog_clear"],
        ),
    ],
)
def test_start_sampling_failure_is_a_rig_error_and_undoes_the_setup(fake, failing, message, undo):
    rig, board = make_rig(**fake)
    rig.write(1.0)  # a voltage on the motor before start_sampling fails
    with pytest.raises(RigError, match="quanser: cannot sample on the board's clock: " + message):
        rig.start_sampling(PERIOD, TIMEOUT)
    failed_at = board.names().index(failing)
    assert board.names()[failed_at + 1 :] == ["write_analog", *undo]  # 0 V, then the undo
    assert board.motor_volts == 0.0
    assert not rig.hardware_timed
    rig.close()
    assert board.closed and board.motor_volts == 0.0
    assert "watchdog_reload" not in board.names() and "task_read" not in board.names()


def test_start_sampling_refusals():
    rig = QuanserRig(hil_factory=lambda card_type, card_id: FakeBoard(FakeClock()))
    with pytest.raises(RigError, match="start_sampling on a board that is not open"):
        rig.start_sampling(PERIOD, TIMEOUT)
    rig, board = make_rig()
    before = list(board.calls)
    for args, match in [
        ((0.0, TIMEOUT), r"period_s: must be finite and in \[1e-05, 1\], got 0.0"),
        ((math.nan, TIMEOUT), "period_s: must be finite"),
        ((PERIOD, PERIOD), r"watchdog_timeout_s: must be finite and in \[0.002, 1\], got 0.001"),
        ((PERIOD, 10.0), r"watchdog_timeout_s: must be finite and in \[0.002, 1\], got 10.0"),
        ((PERIOD, True), "watchdog_timeout_s: expected a real number"),
    ]:
        with pytest.raises(ConfigError, match=match):
            rig.start_sampling(*args)
    assert board.calls == before  # nothing reached the board
    assert not rig.hardware_timed
    rig.start_sampling(PERIOD, TIMEOUT)
    with pytest.raises(RigError, match="start_sampling was already called"):
        rig.start_sampling(PERIOD, TIMEOUT)
    assert rig.hardware_timed
    rig.close()


def test_a_stopped_task_is_a_rig_error():
    rig, board = started()

    def short_read(task, num_samples, *buffers):
        board._call("task_read", num_samples)
        return 0  # the task stopped: no sample

    board.task_read = short_read  # type: ignore[method-assign]
    with pytest.raises(RigError, match=r"sampling task stopped \(task_read returned 0 of 1"):
        rig.read()
    rig.close()
    assert board.closed


def test_a_failing_task_read_is_a_rig_error_with_the_hil_message():
    rig, board = started(fail={"task_read": 2})
    step(rig, board, 1.0, 0.1 * PERIOD)
    with pytest.raises(RigError, match=r"quanser: read failed \(-1234: task_read failed\)"):
        rig.read()
    rig.close()
    assert board.closed and board.motor_volts == 0.0
