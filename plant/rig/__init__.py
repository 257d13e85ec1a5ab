"""The hardware interface: a ``Rig`` protocol and two backends (docs/hardware.md).

A rig is opened, read (hub encoder counts -> theta, strain-gauge volts -> alpha by
Appendix A, a time stamp), written (the motor voltage) and closed; it also owns the clock the
runner paces itself by (:meth:`Rig.now`, :meth:`Rig.wait_until`), so the same runner drives

- :class:`SimulatedRig`: the higher-fidelity plant of :mod:`plant.hifi_sim` behind the same
  calls, either in simulated time (``real_time=False``: ``wait_until`` jumps the clock, fast,
  for tests) or paced by the wall clock (``real_time=True``: the plant is integrated up to
  the wall-clock time of every read and write, so computation time really delays the
  voltage);
- :class:`QuanserRig`: a Quanser board (Q2-USB by default) over ``quanser.hardware.HIL``
  from Quanser's QUARC / Quanser SDK Python packages. They are not on PyPI, so the import is
  lazy; without them, opening the rig raises a :class:`RigUnavailableError` saying how to
  install them. A ``hil_factory`` argument replaces the real HIL (tests use a fake).

Every rig is a context manager; closing a rig writes 0 V first. Safety (limits, 0 V on every
exit path, logs) is the runner's job (``tuner.hardware.runner``); a rig refuses non-finite
voltages, clamps to its output range (its :attr:`~Rig.amplifier_limit_V`) and returns the
voltage it applied. After :meth:`~Rig.start_sampling` its watchdog is armed: every write
reloads it, and when the writes stop for longer than the timeout (the controlling process hung
or was killed) the motor goes to 0 V without the program's help (docs/hardware.md, section 5).

Modules: :mod:`plant.rig.base` (the protocol, :class:`Measurement`, :class:`WallClock` and the
plumbing the backends share), :mod:`plant.rig.simulated` and :mod:`plant.rig.quanser`.
"""

from plant.errors import RigError, RigUnavailableError
from plant.rig.base import Measurement, Rig, WallClock
from plant.rig.quanser import QUANSER_INSTALL_HINT, QuanserRig
from plant.rig.simulated import SimulatedRig

__all__ = [
    "QUANSER_INSTALL_HINT",
    "Measurement",
    "QuanserRig",
    "Rig",
    "RigError",
    "RigUnavailableError",
    "SimulatedRig",
    "WallClock",
]
