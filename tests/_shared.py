"""What the tests share: the plant, the experiment, named gain sets, validation records, the
stored files and the JSON writer of edited documents (a module, so tests import it like
``_configs``; ``conftest.py`` builds its gains-file fixture from it).

``TABLE1`` is the code's default plant, ``FlexibleLinkParams()``; the paper's Table 1 as
literal numbers, independent of the code, is ``_reference.TABLE1_BY_HAND``. The paper's own
gains are ``tuner.control.cl_gains.PAPER_GAINS``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from plant.parameters import ACTUATOR_LIMIT_V, FlexibleLinkParams
from tuner.control.cl_gains import CLGains

DATA = Path(__file__).with_name("data")
"""tests/data: the stored files the tests read."""
V1_FILE = DATA / "gains_v1_default_tune.json"
"""A real version-1 gains file: the default `cltune tune` of 2026-12-15 (commit 1759cd2)."""

TABLE1 = FlexibleLinkParams()
"""The nominal plant: Table 1 as cltune's defaults."""
STEP = math.radians(50.0)
"""The paper's 50 deg hub step (rad)."""
V_MAX = ACTUATOR_LIMIT_V
"""The SRV02 command limit of the experiment (V)."""

GOOD = CLGains(a1=108.0, a2=-75.33, a3=104.08, epsilon=0.3463, c0=0.9606)
"""All-mode gains, stable on the sampled 3-mode loop (spectral radius 0.9978 at 1 kHz): settle
at 1.40 s with 4 % overshoot and a 2.2 deg peak tip deflection on the simulated rig."""
STABLE = CLGains(a1=100.0, a2=-65.0, a3=65.0, epsilon=3.6, c0=2.4)
"""Stable on the sampled 3-mode loop over the whole default box, both readings (max spectral
radius 0.99847); settles in ~2.3 s."""
UNSTABLE = CLGains(a1=108.0, a2=-82.24441757, a3=158.2637876, epsilon=0.22473565, c0=3.33722938)
"""K = [14.04, -1.466, 1.510, 0.0565] (the old default all-mode result): unstable on the
sampled 3-mode loop with the gauge."""

DAMPED = CLGains(epsilon=2.6, c0=5.0)
"""Well-damped gains on the design model (docs/reproduction.md): settle in 1.93 s, no overshoot,
inside 4.2 V. The paper's own gains ring for > 30 s, which would only compare noise."""

PASSED = {"verdict": "pass", "model": "test"}
"""The smallest validation record that lets a gains file run (model "test")."""
LOOP_500 = {"rate_hz": 500.0, "filter_cutoff_hz": 40.0, "filter_damping": 0.8, "delay_samples": 0}
"""A 500 Hz loop with 40 Hz filters (not the defaults)."""
PASSED_500 = {**PASSED, "loop": LOOP_500}
"""A passed record validated on ``LOOP_500``."""


def write_json(path: Path, doc: Any) -> Path:
    """Write ``doc`` (a gains document, edited or not) as JSON text to ``path``; return it."""
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path
