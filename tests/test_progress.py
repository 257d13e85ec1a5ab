"""Progress lines and bars (tuner.progress) and the yield text, through the library and the
CLI: a bar with its total only on a terminal, plain lines in a log, nothing with --quiet."""

from __future__ import annotations

import io
import re
import sys

import pytest

from tuner.progress import Reporter, counting, format_yield


class _Terminal(io.StringIO):
    """A stream that says it is a terminal."""

    def isatty(self) -> bool:
        return True


BAR_END = re.compile(r"demo: 100%\|.*\| 7/7 ")


def _count(progress, total: int = 7) -> None:
    with counting(progress, total, "demo") as advance:
        progress("a line")
        for _ in range(total):
            advance()


def test_a_terminal_shows_a_bar_that_reaches_its_total() -> None:
    stream = _Terminal()
    _count(Reporter(stream))
    text = stream.getvalue()
    assert "\r" in text and "0/7" in text
    assert BAR_END.search(text), text
    assert "a line\n" in text  # the lines still show, above the bar


def test_a_log_gets_the_lines_and_no_bar() -> None:
    stream = io.StringIO()  # isatty() is False
    _count(Reporter(stream))
    assert stream.getvalue() == "a line\n"


def test_quiet_shows_nothing_even_on_a_terminal() -> None:
    stream = _Terminal()
    _count(Reporter(stream, quiet=True))
    assert stream.getvalue() == ""


def test_counting_on_a_plain_callable_only_passes_the_lines() -> None:
    lines: list[str] = []
    _count(lines.append)
    assert lines == ["a line"]


def test_nested_bars_each_reach_their_total(monkeypatch) -> None:
    closed: list[tuple[str, int, int]] = []
    close = Reporter.close

    def spy(self: Reporter) -> None:  # each bar's count as it closes
        bar = self._open[-1]
        closed.append((bar.desc, bar.n, bar.total))
        close(self)

    monkeypatch.setattr(Reporter, "close", spy)
    stream = _Terminal()
    progress = Reporter(stream)
    with counting(progress, 2, "outer") as outer:
        for _ in range(2):
            with counting(progress, 3, "inner") as inner:
                for _ in range(3):
                    inner()
            outer()
    assert closed == [("inner", 3, 3), ("inner", 3, 3), ("outer", 2, 2)]
    assert re.search(r"outer: 100%\|.*\| 2/2 ", stream.getvalue())  # the outer one stays
    assert progress._open == []


def test_a_bar_is_closed_on_an_error() -> None:
    progress = Reporter(_Terminal())
    with pytest.raises(RuntimeError, match="boom"), counting(progress, 4, "demo"):
        raise RuntimeError("boom")
    assert progress._open == []


# --------------------------------------------------------------------------- yield text
@pytest.mark.parametrize(
    ("passed", "total", "text"),
    [
        (10000, 10000, "100.0%"),  # nothing fails: 100.0 %
        (9999, 10000, "99.9%"),  # 99.99 % would round to 100.0
        (9995, 10000, "99.9%"),  # 99.95 %: likewise
        (9990, 10000, "99.9%"),
        (2, 3, "66.6%"),  # 66.67 % rounded down, not to 66.7
        (1, 1000, "0.1%"),
        (1, 10000, "< 0.1%"),  # something passes: not 0.0 %
        (0, 10, "0.0%"),  # all fail
        (0, 0, "—"),
    ],
)
def test_a_yield_rounds_down(passed, total, text) -> None:
    assert format_yield(passed, total) == text


def test_a_yield_is_100_only_without_failures() -> None:
    for total in (1, 7, 999, 1000, 1001, 12345):
        assert format_yield(total, total) == "100.0%"
        if total > 1:
            assert format_yield(total - 1, total) != "100.0%", total
            assert format_yield(1, total) != "0.0%", total


# --------------------------------------------------------------------------- the CLI
@pytest.mark.slow
def test_validate_shows_a_bar_on_a_terminal_and_none_quiet_or_in_a_log(
    tmp_path, capsys, monkeypatch
) -> None:
    from _shared import TABLE1

    from tuner.cli import main
    from tuner.cli._common import ExitCode
    from tuner.control.cl_gains import PAPER_GAINS
    from tuner.control.gains_file import write_gains_file

    gains = tmp_path / "paper.json"
    write_gains_file(gains, PAPER_GAINS, TABLE1)
    argv = ["validate", str(gains), "--samples", "30", "--workers", "1", "--fidelity", "design"]
    failed = ExitCode.VALIDATION_FAILED  # the paper's gains miss the default spec on every plant

    assert main([*argv, "--out", str(tmp_path / "log")]) == failed
    err = capsys.readouterr().err
    assert "\r" not in err and "|" not in err
    assert "validate: 30 iid samples" in err and "tasks done" in err

    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert main([*argv, "--out", str(tmp_path / "tty")]) == failed
    err = capsys.readouterr().err
    assert re.search(r"validate: simulations: 100%\|.*\| 30/30 ", err), err
    assert "validate: 30 iid samples" in err and "tasks done" not in err  # the bar counts

    assert main([*argv, "--quiet", "--out", str(tmp_path / "quiet")]) == failed
    out, err = capsys.readouterr()
    assert err == ""
    assert "yield" in out and "wrote" in out  # the result still shows


@pytest.mark.parametrize(
    ("violating", "shown"), [(0, "100.0%"), (1, "99.9%"), (5, "99.9%"), (10000, "0.0%")]
)
def test_the_validate_yield_line_is_100_only_without_violations(violating, shown) -> None:
    from types import SimpleNamespace

    import numpy as np

    from tuner.analysis.montecarlo import _controller_result
    from tuner.sim.metrics import METRIC_NAMES
    from tuner.tuning.specification import Specification

    n = 10000
    metrics = np.zeros((n, len(METRIC_NAMES)))
    metrics[:, METRIC_NAMES.index("settling_time_s")] = 1.0  # settled
    metrics[:violating, METRIC_NAMES.index("settling_time_s")] = np.inf  # never settles
    law = SimpleNamespace(K=np.zeros(4), label="test law")
    candidate = SimpleNamespace(name="tuned", law=law, spec=SimpleNamespace(v_max=4.2))
    lines: list[str] = []
    spec = Specification()
    result = _controller_result(candidate, metrics, METRIC_NAMES, spec, 0.99, lines.append)
    assert result.violations == violating
    assert f"yield {shown} ({violating} of {n} violate" in lines[0]


def test_the_report_settled_share_never_rounds_up_to_100() -> None:
    from tuner.tuning.report import _settled

    assert _settled({"records": 10000, "settled_fraction": 9995 / 10000}) == "99.9%"
    assert _settled({"records": 512, "settled_fraction": 1.0}) == "100.0%"
    assert _settled({"count": 3, "settled_fraction": 2 / 3}) == "66.6%"
