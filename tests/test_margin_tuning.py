"""Margins in the specification (issue 20, items 3 and 4): the spec fields and flags, the
smooth margin constraints of the spec tuner (values and gradients), the exact check that
decides shipping, and the refusal of the landed main's default gains with the delay margin
named as binding."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from plant.errors import ConfigError
from plant.uncertainty import UncertaintyBox
from tuner.sim.margins import delay_margin, loop_margins
from tuner.sim.sampled_loop import LoopModel, discretise, discretise_sets
from tuner.tuning.config import load_tune_config
from tuner.tuning.margin_terms import (
    DELAY_SLACK,
    DISK_SLACK,
    MarginTerms,
    margin_record,
    scenario_margins,
)
from tuner.tuning.specification import Specification

K_MAIN = np.array([13.860124733008231, -3.796485917016049, 0.16290156904289985, -0.4456585065])
"""The default `cltune tune` gains of the landed main before margins were asked for."""
BOX = UncertaintyBox.default()
SCENARIOS = BOX.sample_scenarios(6, seed=11)


def test_spec_margin_fields_are_validated() -> None:
    spec = Specification()
    assert spec.disk_margin_min == 0.3 and spec.delay_margin_s_min == 0.001
    for field, bad in (
        ("disk_margin_min", 2.0),
        ("disk_margin_min", -0.1),
        ("disk_margin_min", math.nan),
        ("delay_margin_s_min", -1e-3),
        ("delay_margin_s_min", math.inf),
    ):
        with pytest.raises(ConfigError, match=field):
            Specification(**{field: bad})


def test_margin_flags_reach_the_spec(cli) -> None:
    code, _, err = cli(["tune", "--disk-margin-min", "2", "--out", "/nonexistent/x"])
    assert code == 2 and "spec.disk_margin_min" in err
    code, _, err = cli(["tune", "--delay-margin-min", "-0.001", "--out", "/nonexistent/x"])
    assert code == 2 and "spec.delay_margin_s_min" in err
    cfg = load_tune_config(overrides={"spec": {"disk_margin_min": 0.4, "delay_margin_s_min": 0}})
    assert cfg.specification.disk_margin_min == 0.4
    assert cfg.specification.delay_margin_s_min == 0


def test_constraint_gradients_match_finite_differences() -> None:
    plants = [discretise(SCENARIOS, LoopModel(alpha_source=s)) for s in ("gauge", "tip")]
    terms = MarginTerms(plants, disk_min=0.3, delay_min_s=1e-3)
    v, J = terms(K_MAIN)
    assert v.shape == (terms.size,) and J.shape == (terms.size, 4)
    for j in range(4):
        h = 1e-6 * max(1.0, abs(K_MAIN[j]))
        dK = np.eye(4)[j] * h
        fd = (terms(K_MAIN + dK)[0] - terms(K_MAIN - dK)[0]) / (2 * h)
        assert np.allclose(fd, J[:, j], rtol=1e-3, atol=1e-5 * np.max(np.abs(J[:, j])))


def test_constraint_sign_follows_the_exact_margins() -> None:
    """A row is <= 0 when the exact margin is comfortably above its limit and > 0 when it is
    below, for the disk margin and the delay margin alike."""
    pl = discretise(SCENARIOS, LoopModel())
    disk = loop_margins(K_MAIN, pl, delay=False).disk
    delay = delay_margin(K_MAIN, pl)
    S = pl.size
    for i in range(S):
        one = pl.subset([i])
        low = MarginTerms([one], disk_min=0.9 * disk[i] / (1 + DISK_SLACK), delay_min_s=0)
        high = MarginTerms([one], disk_min=min(1.1 * disk[i], 1.99), delay_min_s=0)
        assert low(K_MAIN)[0][0] <= 0 < high(K_MAIN)[0][0]
        if math.isfinite(delay[i]) and delay[i] > 2e-4:
            low = MarginTerms([one], disk_min=0, delay_min_s=0.8 * delay[i] / DELAY_SLACK)
            high = MarginTerms([one], disk_min=0, delay_min_s=1.2 * delay[i] / DELAY_SLACK)
            assert low(K_MAIN)[0][0] <= 0 < high(K_MAIN)[0][0]


def test_fast_check_agrees_with_the_exact_margins_where_it_decides() -> None:
    pl = discretise(BOX.sample_scenarios(40, seed=5), LoopModel())
    disk, delay = scenario_margins(K_MAIN, pl, disk_min=0.3, delay_min_s=1e-3)
    exact_disk = loop_margins(K_MAIN, pl, delay=False).disk
    exact_delay = delay_margin(K_MAIN, pl)
    assert disk.min() == pytest.approx(exact_disk.min(), rel=1e-9)
    assert delay.min() == pytest.approx(exact_delay.min(), rel=1e-9)
    assert np.array_equal(disk < 0.3, exact_disk < 0.3)
    assert np.array_equal(delay < 1e-3, exact_delay < 1e-3)


@pytest.mark.slow
def test_default_gains_of_main_are_refused_with_the_delay_margin_binding() -> None:
    """The landed main's default gains meet the step spec but not the margins: the ship
    check's record fails, and its first line names the delay margin, its value and the
    plant."""
    cfg = load_tune_config()
    sets = cfg.scenario_sets()
    plants = discretise_sets(cfg.loop, {"holdout": sets["holdout"]})
    rec = margin_record(K_MAIN, cfg, plants, search=True)
    assert rec["verdict"] == "fail"
    first = rec["violations"][0]
    assert first.startswith("delay margin") and "< 1 ms" in first and "K_st" in first
    worst = min(rec["worst"][s]["delay_s"]["value"] or math.inf for s in rec["worst"])
    assert worst < 1e-3
    json.dumps(rec, allow_nan=False)  # the record goes into the gains file as it is


@pytest.mark.slow
def test_unreachable_margin_exits_4_naming_it(tmp_path, cli) -> None:
    """A margin the 4-gain law cannot reach with the step spec: exit 4, no gains, and the
    reason names the disk margin with its value and plant."""
    from _configs import TINY_SPEC

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(
        TINY_SPEC.replace("[spec]\n", '[spec]\nfamilies = ["compensate"]\n'), encoding="utf-8"
    )
    out = tmp_path / "out"
    argv = ["tune", "--config", str(cfg), "--out", str(out), "--disk-margin-min", "1.9"]
    code, stdout, stderr = cli(argv)
    assert code == 4, stderr
    assert not (out / "gains.json").exists()
    assert "disk margin" in stdout and "< 1.9" in stdout and "K_st" in stdout


@pytest.mark.slow
def test_default_gains_of_main_fail_the_ship_gate_naming_the_delay_margin() -> None:
    """The gate of the spec job refuses a family whose margins fail, naming the delay
    margin (this is why exit 4 names it)."""
    from types import SimpleNamespace

    from tuner.tuning.spec_job import _gate

    cfg = load_tune_config()
    sets = cfg.scenario_sets()
    plants = discretise_sets(cfg.loop, {"holdout": sets["holdout"][:64]})
    rec = margin_record(K_MAIN, cfg, plants, search=False)
    table = {"tuned (compensate)": {"loop_check": {"verdict": "pass"}, "margins": rec}}
    results = {"compensate": SimpleNamespace(best=SimpleNamespace(met=True))}
    shipped, notes = _gate(results, "compensate", table, lambda _: None)
    assert shipped is None
    assert notes[0].startswith("the compensate result breaks the margins: delay margin")


def test_loader_export_and_rig_show_the_recorded_margins(tmp_path, cli) -> None:
    from plant.parameters import FlexibleLinkParams
    from tuner.control.cl_gains import CLGains
    from tuner.control.export import export_source, read_for_export, render
    from tuner.control.gains_file import load_gains_file, write_gains_file

    loop = {"rate_hz": 1000.0, "filter_cutoff_hz": 50.0, "filter_damping": 0.9, "delay_samples": 0}
    gains = CLGains(a1=108.0, a2=-75.33, a3=104.08, epsilon=0.3463, c0=0.9606)
    for delay_s, why in (
        (
            0.0012,
            "the file's delay margin is 1.200 ms (1.20 samples), but the spec was not "
            "checked there",
        ),
        (0.0004, "1 ms of extra delay is beyond the file's delay margin 0.400 ms (0.40 samples)"),
    ):
        margins = {
            "verdict": "pass",
            "sets": {"holdout": 8},
            "worst_case_search": True,
            "worst": {"gauge": {"disk": {"value": 0.35}, "delay_s": {"value": delay_s}}},
        }
        path = write_gains_file(
            tmp_path / f"g{delay_s}.json",
            gains,
            FlexibleLinkParams(),
            validation={"verdict": "pass", "model": "test", "loop": loop, "margins": margins},
        )
        loaded = load_gains_file(path)
        assert loaded.margins == {"disk": 0.35, "delay_s": delay_s}
        assert loaded.margins_text.startswith("worst disk 0.350 (+-3.07 dB")
        assert "over holdout 8, worst-case search" in loaded.margins_text
        loaded, data = read_for_export(path)
        src = export_source(loaded, data, source=str(path), target="c")
        assert src.provenance["validation_margins"] == loaded.margins_text
        assert loaded.margins_text in render("python", src).decode()
        argv = ["rig", "--backend", "sim", str(path), "--duration", "0.2"]
        code, _, err = cli([*argv, "--output-delay-samples", "1", "--out", str(tmp_path / "r")])
        assert code == 2 and why in err, err
        assert not (tmp_path / "r").exists()
