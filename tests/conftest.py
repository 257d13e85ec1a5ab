"""Shared test helpers: the in-process command-line runner and the tiny-study loader.

``run_cli(argv, capsys)`` (also the fixture ``cli``) runs ``tuner.cli.main`` in this process
and returns (exit code, stdout, stderr); ``study_config(text)`` writes a study TOML to a
fresh folder and loads it as a :class:`~tuner.tuning.config.TuneConfig`.

Slow tests carry ``@pytest.mark.slow`` (``--strict-markers`` refuses unknown marks);
``pytest -m "not slow"`` is the fast local loop, CI runs every test (README, "Set-up").
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """``tuner.cli.main(argv)`` -> (exit code, stdout, stderr); argparse's ``SystemExit``
    (``--help``, a bad flag) becomes its code."""
    from tuner.cli import main

    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str]) -> Callable[[list[str]], tuple[int, str, str]]:
    """``cli(argv)`` -> (exit code, stdout, stderr) of ``cltune argv``, run in-process."""
    return lambda argv: run_cli(argv, capsys)


@pytest.fixture(scope="session")
def study_config(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Any]:
    """``study_config(text, overrides=None)``: write ``text`` as ``tiny.toml`` in a fresh
    folder and return ``load_tune_config`` of it (a :class:`TuneConfig`)."""
    from tuner.tuning.config import load_tune_config

    def load(text: str, overrides: dict[str, Any] | None = None) -> Any:
        path = tmp_path_factory.mktemp("study") / "tiny.toml"
        path.write_text(text, encoding="utf-8")
        return load_tune_config(path, overrides=overrides)

    return load
