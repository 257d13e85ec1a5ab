"""Why the sampled-loop certificate cannot exist (tuner/analysis/certificate/diagnosis.py):
the pair test on closed loops built by hand, the critical mode against closed forms, and
``cltune certify`` stopping at the pair test with the reason in numbers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from tuner.analysis.certificate.diagnosis import critical_mode, pair_test
from tuner.analysis.certificate.lmi import DiscreteLyapunovLMI

RATE = 1000.0
PRE_MARGIN_GAINS = Path(__file__).parent / "data" / "gains_v1_default_tune.json"
"""The default tune before the margins: K = [13.8601, -3.7965, 0.16290, -0.44566]."""


def _oscillator(f_hz: float, zeta: float) -> np.ndarray:
    """x = [position, velocity] of a damped oscillator, continuous (2, 2)."""
    w = 2 * math.pi * f_hz
    return np.array([[0.0, 1.0], [-(w**2), -2 * zeta * w]])


def _pair(zeta: float, freqs=(60.0, 75.0)) -> tuple[np.ndarray, np.ndarray]:
    """(continuous, sampled at 1 kHz) oscillators at ``freqs``, stacks (2, 2, 2)."""
    Ac = np.array([_oscillator(f, zeta) for f in freqs])
    return Ac, np.array([scipy.linalg.expm(a / RATE) for a in Ac])


def _solve(As: np.ndarray, rho: float) -> str:
    return DiscreteLyapunovLMI(As).solve(rho, "CLARABEL")[0]


def _pair_test(A: np.ndarray):
    radius = np.max(np.abs(np.linalg.eigvals(A)), axis=1)
    rho = math.exp(-1e-3 * -math.log(radius.max()))  # the certificate's first target
    return pair_test(A, radius, rho, _solve)


def test_lightly_damped_pair_at_two_frequencies_admits_no_common_lyapunov_function():
    _, A = _pair(0.0003)
    assert np.all(np.max(np.abs(np.linalg.eigvals(A)), axis=1) < 1.0)  # each one stable
    out = _pair_test(A)
    assert out.pairs == 1 and [set(p) for p in out.failed] == [{0, 1}]
    assert out.undecided == []


def test_well_damped_pair_or_one_frequency_passes_the_pair_test():
    _, A = _pair(0.2)
    assert _pair_test(A).failed == []
    _, A = _pair(0.0003, freqs=(60.0, 60.0))
    assert _pair_test(A).failed == []


def test_critical_mode_against_closed_forms():
    zeta = (0.0003, 0.002)
    freqs = (60.0, 75.0)
    Ac = np.array([_oscillator(f, z) for f, z in zip(freqs, zeta, strict=True)])
    A = np.array([scipy.linalg.expm(a / RATE) for a in Ac])
    m = critical_mode(A, Ac, RATE)
    damped = [f * math.sqrt(1 - z**2) for f, z in zip(freqs, zeta, strict=True)]
    assert m.link_mode == 1
    assert m.freq_hz == pytest.approx((min(damped), max(damped)), rel=1e-9)
    assert m.damping_min == pytest.approx(0.0003, rel=1e-6)
    assert m.open_loop_damping_min == pytest.approx(0.0003, rel=1e-9)
    assert m.worst == 0
    assert m.spectral_radius == pytest.approx(math.exp(-0.0003 * 2 * math.pi * 60 / RATE))


@pytest.mark.slow
def test_certify_stops_at_the_pair_test_and_says_why(cli, tmp_path):
    code, out, _ = cli(
        ["certify", str(PRE_MARGIN_GAINS), "--validation-samples", "0", "--out", str(tmp_path)]
    )
    assert code == 3
    assert "no common quadratic Lyapunov function can exist" in out
    assert "critical mode: link mode 3" in out
    doc = json.loads((tmp_path / "certificate.json").read_text())
    gauge = doc["readings"]["gauge"]
    assert gauge["status"] == "no_common_lyapunov"
    mode = gauge["diagnosis"]["critical_mode"]
    assert mode["link_mode"] == 3 and mode["closed_loop_damping_min"] < 1e-3
    assert 60.0 < mode["freq_hz_max"] < 80.0
    assert mode["max_spectral_radius"] == pytest.approx(gauge["max_spectral_radius"])
    pairs = gauge["diagnosis"]["pair_test"]
    assert pairs["pairs"] == 28 and len(pairs["failed"]) >= 20
    # stopped at the pair test: only two-scenario SDPs, no bisection on the full set
    assert len(gauge["lmi_solves"]) == 28
    assert all(len(e["pair"]) == 2 for e in gauge["lmi_solves"])
    assert len(gauge["working_set"]) == 2
