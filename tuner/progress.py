"""What a running job tells the user: progress lines, progress bars, and a yield as text.

The library never prints. Its functions take ``progress``, a callable that takes one line of
text (``progress("tune: ...")``); the CLI passes a :class:`Reporter`, which is such a
callable and also counts units of work: a library loop wraps itself in :func:`counting`::

    with counting(progress, total=len(starts), desc="tune [all] starts") as advance:
        for z0 in starts:
            ...
            advance()

:func:`counting` gives a plain callable (a ``lambda``, ``print``) a no-op ``advance``, so
every existing caller keeps working. A :class:`Reporter` shows a tqdm bar with an ETA on
its stream only when the stream is a terminal; otherwise (a log, CI) only the text lines,
without bar control characters; ``quiet`` drops both.

This module imports nothing from :mod:`tuner` (every layer may use it).
"""

from __future__ import annotations

import contextlib
import shutil
import sys
from collections.abc import Callable, Iterator
from typing import Any, TextIO

__all__ = ["Reporter", "counting", "format_yield", "shows_bars"]


class Reporter:
    """Progress lines and bars on ``stream`` (default: stderr; stdout holds the result).

    Parameters
    ----------
    stream : text stream, optional
        Where lines and bars go; bars only when ``stream.isatty()`` is true.
    quiet : bool
        No lines and no bars (errors and the result are the CLI's, not this object's).
    bars : bool, optional
        Force bars on or off (default: whether ``stream`` is a terminal).
    """

    def __init__(
        self, stream: TextIO | None = None, *, quiet: bool = False, bars: bool | None = None
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.quiet = quiet
        if bars is None:
            isatty = getattr(self.stream, "isatty", None)
            bars = bool(isatty and isatty())
        self.bars = bars and not quiet
        self._open: list[Any] = []  # the tqdm bars, outermost first

    def __call__(self, msg: str) -> None:
        """One progress line (above the bars when bars are shown)."""
        if self.quiet:
            return
        if self._open:
            from tqdm import tqdm

            tqdm.write(msg, file=self.stream)
        else:
            print(msg, file=self.stream, flush=True)

    def start(self, total: int, desc: str) -> None:
        """Open a bar of ``total`` units (nested inside the open ones, if any)."""
        if not self.bars:
            self._open.append(None)
            return
        from tqdm import tqdm

        size = shutil.get_terminal_size()
        self._open.append(
            tqdm(
                total=total,
                desc=desc,
                file=self.stream,
                position=len(self._open),
                leave=not self._open,
                # a terminal that reports no size (0 x 0) would hide the bar: 80 x 24 then
                ncols=size.columns,
                nrows=size.lines,
                bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}]",
            )
        )

    def advance(self, n: int = 1) -> None:
        """``n`` more units done on the innermost open bar."""
        if self._open and self._open[-1] is not None:
            self._open[-1].update(n)

    def close(self) -> None:
        """Close the innermost open bar."""
        if self._open:
            bar = self._open.pop()
            if bar is not None:
                bar.close()


@contextlib.contextmanager
def counting(
    progress: Callable[[str], None], total: int, desc: str
) -> Iterator[Callable[..., None]]:
    """``advance(n=1)`` of a bar of ``total`` units on ``progress`` (a no-op for a progress
    callable without bars); the bar is closed on leaving, also on an error."""
    start = getattr(progress, "start", None)
    if start is None:
        yield lambda n=1: None
        return
    start(int(total), desc)
    try:
        yield progress.advance  # type: ignore[attr-defined]
    finally:
        progress.close()  # type: ignore[attr-defined]


def shows_bars(progress: Callable[[str], None]) -> bool:
    """Whether ``progress`` draws bars (a line that only counts, ``"3/8 tasks done"``, is
    then left out: the bar shows it)."""
    return bool(getattr(progress, "bars", False))


def format_yield(passed: int, total: int) -> str:
    """The share of ``passed`` of ``total`` cases as ``"99.9%"``, rounded down.

    Rounded down to 0.1%, so a yield shows 100.0% only when nothing fails and 0.0% only
    when nothing passes (a share below 0.1% shows as ``"< 0.1%"``).

    Parameters
    ----------
    passed, total : int
        Cases that pass, and all cases (``total >= 1``; 0 gives ``"—"``).
    """
    if total <= 0:
        return "—"
    if 0 < passed < total and passed * 1000 < total:
        return "< 0.1%"
    tenths = 1000 * passed // total  # whole tenths of a per cent, rounded down
    return f"{tenths / 10:.1f}%"
