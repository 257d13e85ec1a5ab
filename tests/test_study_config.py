"""Study configs are checked like tune configs, all before any figure is written (issue 19).

On a14dc33 ``[[case]] epsilom = 20`` ran Fig. 2 with the base epsilon, ``[damping_scan]
pointz = 5`` was ignored, and ``points = -1``, ``c0_min = 0``, strings for numbers or an
unknown ``[base_gains]`` key ended in a traceback after the case figures were written.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from _cli import run_cli
from _configs import TINY_SWEEPS
from _shared import V1_FILE

from tuner.analysis.studies import STUDIES_DIR, check_study

SWEEPS = TINY_SWEEPS


def test_every_shipped_study_config_passes_its_check() -> None:
    folders = sorted(p.parent for p in STUDIES_DIR.glob("*/config.toml"))
    assert {f.name for f in folders} >= {"paper_sweeps", "pareto", "robustness", "sensitivity"}
    for folder in folders:
        kind, plan, where = check_study(str(folder))
        assert plan is not None and where == folder and callable(kind.run)


def _study(tmp_path: Path, capsys, text: str) -> tuple[int, str, Path]:
    folder = tmp_path / "study"
    folder.mkdir()
    (folder / "config.toml").write_text(text, encoding="utf-8")
    out = tmp_path / "out"
    code, _, err = run_cli(["study", str(folder), "--out", str(out), "-q"], capsys)
    return code, err, out


def _scan(table: str) -> str:
    """The tiny sweeps study with a ``[damping_scan]`` table of ``table``'s lines."""
    return SWEEPS + "[damping_scan]\n" + table


BAD_SWEEPS = [
    (
        SWEEPS.replace("epsilon = 30.0", "epsilom = 20.0"),
        "case[0]: unknown key(s) epsilom; did you mean epsilon? known: c0, controller,",
    ),
    (
        _scan("pointz = 5\n"),
        "damping_scan: unknown key(s) pointz; did you mean points?",
    ),
    (SWEEPS + "[base_gains]\na_1 = 1.0\n", "base_gains: unknown key(s) a_1; did you mean a1?"),
    (SWEEPS + "[damping_scans]\npoints = 5\n", "unknown table(s) damping_scans; did you mean"),
    (
        _scan("points = -1\n"),
        "damping_scan.points: expected a whole number between 2 and 10000, got -1",
    ),
    (_scan("c0_min = 0\n"), "damping_scan.c0_min: must be finite and > 0"),
    (
        _scan("c0_min = 5.0\nc0_max = 1.0\n"),
        "damping_scan.c0_max: must be finite and > 5",
    ),
    (_scan('c0_max = "50"\n'), "damping_scan.c0_max: expected a real number"),
    (_scan("epsilon = 20.0\n"), "damping_scan.epsilon: expected a non-empty"),
    (
        _scan("epsilon = [20.0, -1.0]\n"),
        "damping_scan.epsilon[1]: gains break the positivity",
    ),
    (SWEEPS.replace("c0 = 0.2", 'c0 = "0.2"'), "case[0].c0: expected a real number, got '0.2'"),
    (SWEEPS.replace("c0 = 0.2", "c0 = -0.2"), "case[0]: gains break the positivity"),
    (SWEEPS.replace("duration_s = 0.2", 'duration_s = "4"'), "experiment.duration_s: expected"),
    (SWEEPS + "[base_gains]\na2 = 1000.0\n", "base_gains: gains break the positivity"),
    (SWEEPS + '[base_gains]\na1 = "108"\n', "base_gains.a1: expected a real number"),
    (
        SWEEPS.replace("[experiment]\n", "[experiment]\nvoltage_limit_V = 25.0\n"),
        "experiment.voltage_limit_V: must be finite and in (0, 24], got 25.0",
    ),
    (
        SWEEPS + '[[case]]\nfigure = 3\ncontroller = "pfl"\nepsilon = 1.0\n',
        "case[1]: unknown key(s) epsilon; known: controller, figure, omega_n, zeta",
    ),
    (
        SWEEPS + '[[case]]\nfigure = 3\ncontroller = "pfl"\nzeta = 0\n',
        "case[1].zeta: must be finite and > 0, got 0",
    ),
    (
        SWEEPS.replace(
            '[study]\nkind = "paper_sweeps"\n', '[study]\nkind = "paper_sweeps"\nx = 1\n'
        ),
        "study: unknown key(s) x; known: kind",
    ),
]


@pytest.mark.parametrize(("text", "message"), BAD_SWEEPS)
def test_a_bad_paper_sweeps_config_is_refused_before_any_figure(
    tmp_path, capsys, text, message
) -> None:
    code, err, out = _study(tmp_path, capsys, text)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert err.startswith("cltune study: error: ") and message in err, err
    assert "internal error" not in err and not out.exists()


ROBUSTNESS = '[study]\nkind = "robustness"\ngains = "{gains}"\n'


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("[montecarlo]\nsamples = -1\n", "montecarlo.samples: expected a whole number >= 1"),
        ("[montecarlo]\nsample = 10\n", "unknown key(s) in [montecarlo]: sample; did you mean"),
        ('[montecarlo]\nconfidence = "high"\n', "montecarlo.confidence: expected a real number"),
        ("[montecarlo]\nsamples = 1000000000000\n", "montecarlo.samples: needs about"),
        ("[certificate]\nsamples = 1000000000\n", "certificate.samples: needs about"),
        ("[pareto]\npoints = 3\n", "[pareto] is not a table of a robustness study"),
        ('[study]\ncompare = "pfl"\n', "study.compare: expected a list of names"),
        ('[study]\ncertify_also = ["pfl"]\n', "study.certify_also[0]: expected one of paper"),
        ("[study]\nworkers = 0\n", "study.workers: expected a whole number >= 1, got 0"),
    ],
)
def test_a_bad_robustness_config_is_refused_before_the_certificate(
    tmp_path, capsys, extra, message
) -> None:
    text = ROBUSTNESS.format(gains=V1_FILE)
    if extra.startswith("[study]"):
        text = text + extra.removeprefix("[study]\n")
    else:
        text += extra
    code, err, out = _study(tmp_path, capsys, text)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert message in err and "internal error" not in err, err
    assert not out.exists()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            '[study]\nkind = "sensitivity"\ncompare_paper = "yes"\n',
            "study.compare_paper: expected true or false",
        ),
        ('[study]\nkind = "sensitivity"\n[sensitivity]\nclamp = "smoth"\n', "did you mean smooth?"),
        ('[study]\nkind = "pareto"\nworkers = "2"\n', "study.workers: expected a whole number"),
        ('[study]\nkind = "pareto"\n[certificate]\nsamples = 5\n', "[certificate] is not a table"),
    ],
)
def test_the_other_kinds_check_their_tables_too(tmp_path, capsys, text, message) -> None:
    code, err, out = _study(tmp_path, capsys, text)
    assert code == 2 and message in err and not out.exists(), err
