"""Shared test helpers: the in-process command-line runner and the tiny-study loader.

``_cli.run_cli(argv, capsys)`` (also the fixture ``cli``) runs ``tuner.cli.main`` in this process
and returns (exit code, stdout, stderr); ``study_config(text)`` writes a study TOML to a
fresh folder and loads it as a :class:`~tuner.tuning.config.TuneConfig`.

Slow tests carry ``@pytest.mark.slow`` (``--strict-markers`` refuses unknown marks);
``pytest -m "not slow"`` is the fast local loop, CI runs every test (README, "Set-up").
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from _cli import run_cli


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
