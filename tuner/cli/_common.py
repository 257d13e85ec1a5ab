"""What every ``cltune`` command shares: exit codes, the parser and help formatter, argparse
types, the shared flags, output folders, and the translation of library fields into flags.

Library messages name fields (``"samples: expected a whole number >= 1, got 0"``); a
command's :class:`FieldFlags` shows them as the flag the user typed (``--samples: ...``).
"""

from __future__ import annotations

import argparse
import enum
import functools
import inspect
import math
import os
import sys
from collections.abc import Callable, Mapping
from datetime import datetime
from pathlib import Path
from typing import Any, NoReturn

from plant import validation
from plant.errors import ConfigError
from plant.parameters import voltage_limit as _voltage_limit
from tuner.progress import Reporter
from tuner.sim.metrics import StepMetrics

__all__ = [
    "EXIT_MEANINGS",
    "METRIC_ROWS",
    "RIG_EXIT",
    "ExitCode",
    "FieldFlags",
    "HelpFormatter",
    "Parser",
    "add_choice",
    "add_command",
    "add_gains",
    "add_out",
    "add_samples",
    "add_seed",
    "add_whole",
    "bounded_float",
    "check_out_dir",
    "check_out_file",
    "default_out_dir",
    "drop_stream",
    "exit_codes_help",
    "finite_float",
    "format_metrics",
    "gains_path",
    "make_out_dir",
    "out_folder",
    "positive_float",
    "print_progress",
    "print_result",
    "print_wrote",
    "probability",
    "progress_lines",
    "quiet_print",
    "reporter",
    "voltage_limit",
    "whole_number",
]


class ExitCode(enum.IntEnum):
    """The exit codes of ``cltune``, each with its one meaning (``code.meaning``, listed by
    ``cltune --help``). The library returns a verdict (``TuneOutcome.shipped``,
    ``Certificate.certified``, a validation's ``passed``, ``RunResult.status``); the commands
    map it to a code here."""

    meaning: str

    def __new__(cls, value: int, meaning: str) -> ExitCode:
        member = int.__new__(cls, value)
        member._value_ = value
        member.meaning = meaning
        return member

    OK = 0, "done (certified, passed, tuned; a rig step run also settled)"
    ERROR = 2, "bad input or an error to fix: one line on stderr, nothing run"
    NOT_CERTIFIED = 3, "not certified (certify, robustness)"
    NO_GAINS_SHIPPED = (
        4,
        "no gains shipped: none meet the spec or pass the check on the loop that runs (tune)",
    )
    RIG_FAULT = 5, "rig fault (rig)"
    NOT_SETTLED = 6, "step not settled or limit cycle (rig)"
    RECORD_ELSEWHERE = (
        7,
        "the rig ran, but its record could not be completed in the out folder: it is in the "
        "rescue folder named on stderr, or, when no folder could take it, only the rows "
        "streamed before the failure are (rig)",
    )
    IDENTIFY_REFUSED = (
        8,
        "identification refused: a sign or channel mistake, a fit at a bound, or an "
        "implausible estimate (identify)",
    )
    IDENTIFY_UNCERTAIN = (
        9,
        "identified and written, but an estimate's 95 % confidence interval is wider than "
        "its tolerance (identify)",
    )
    VALIDATION_FAILED = 10, "validation failed: a plant outside the spec (validate)"
    GAINS_REFUSED = (
        11,
        "the simulated gains would be refused by a controller: no gains file written (simulate)",
    )
    LIMIT_TRIPPED = 12, "a safety limit tripped (rig)"
    DEADLINE_MISSED = 13, "missed-deadline budget exceeded (rig)"
    INTERRUPTED = (
        130,
        "interrupted (Ctrl-C, SIGTERM, SIGHUP or SIGQUIT; a rig run also SIGUSR1, and stops "
        "at 0 V with its log)",
    )


EXIT_MEANINGS: dict[str, str] = {code.name: code.meaning for code in ExitCode}
"""What each :class:`ExitCode` means, by name."""

RIG_EXIT: dict[str, ExitCode] = {
    "completed": ExitCode.OK,
    "limit": ExitCode.LIMIT_TRIPPED,
    "deadline": ExitCode.DEADLINE_MISSED,
    "fault": ExitCode.RIG_FAULT,
    "not settled": ExitCode.NOT_SETTLED,
    "limit cycle": ExitCode.NOT_SETTLED,
    "interrupted": ExitCode.INTERRUPTED,
}
"""A rig run's status (:class:`tuner.hardware.report.RunResult`) -> exit code; a record
that went elsewhere is :attr:`ExitCode.RECORD_ELSEWHERE` whatever the status."""


def exit_codes_help() -> str:
    """``Exit codes: 0 done ...; 2 ...; ...``: every code and its meaning."""
    return "Exit codes: " + "; ".join(f"{c.value} {c.meaning}" for c in ExitCode) + "."


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each flag's default as ``(default: X)``, except when there is none to show
    (``None``, ``False`` of a switch, an empty list): such a flag's help says what applies."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        default = action.default
        if default is None or default is False or (isinstance(default, list) and not default):
            return action.help
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """An ArgumentParser with :class:`HelpFormatter` whose errors are one line on stderr and
    exit code :attr:`ExitCode.ERROR`."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(ExitCode.ERROR, f"{self.prog}: error: {message}\n")

    def parse_args(  # type: ignore[override]
        self, args: Any = None, namespace: argparse.Namespace | None = None
    ) -> argparse.Namespace:
        """argparse's, but words no parser knows are the subcommand's error (``cltune tune:
        error: unrecognized arguments: ...``): argparse leaves them to the top parser,
        whose message would name no command."""
        ns, extra = self.parse_known_args(args, namespace)
        if extra:
            (self._command_parser(ns) or self).error(f"unrecognized arguments: {' '.join(extra)}")
        return ns

    def _command_parser(self, ns: argparse.Namespace) -> argparse.ArgumentParser | None:
        """The parser of the subcommand ``ns`` names, or None (no subcommands, or none
        chosen)."""
        for action in self._actions:  # argparse has no public list of a parser's actions
            if isinstance(action, argparse._SubParsersAction):
                name = getattr(ns, action.dest, None)
                return action.choices.get(name) if name else None
        return None


# --------------------------------------------------------------------------- field -> flag
class FieldFlags:
    """A command's field -> flag translation for library messages.

    A field with the name of one of the command's flags (``samples`` for ``--samples``,
    ``validation_samples`` for ``--validation-samples``) is that flag; ``renamed`` lists the
    fields whose flag has another name (``theta_d`` -> ``--step-deg``), and maps a field to
    ``None`` when the library's field of that name is not the flag (``objective``, the
    ``[objective]`` table, is not ``--objective``).
    """

    def __init__(self, parser: argparse.ArgumentParser, renamed: Mapping[str, str | None]):
        self._parser = parser
        self._renamed = dict(renamed)

    def flag(self, field: str) -> str | None:
        """The flag of ``field``, or None when the command has none."""
        if field in self._renamed:
            return self._renamed[field]
        # argparse has no public list of a parser's arguments; _actions is that list
        for action in self._parser._actions:
            longs = [s for s in action.option_strings if s.startswith("--")]
            if action.dest == field and longs:
                return longs[0]
        return None

    def translate(self, message: str) -> str:
        """``"<field>: <rule>"`` as ``"<flag>: <rule>"`` when the field has a flag."""
        field, sep, rule = message.partition(": ")
        flag = self.flag(field) if sep else None
        return f"{flag}: {rule}" if flag else message


def add_command(
    sub: argparse._SubParsersAction,
    name: str,
    run: Callable[[argparse.Namespace], int],
    *,
    renamed: Mapping[str, str | None] | None = None,
    **kwargs: Any,
) -> argparse.ArgumentParser:
    """Add the subcommand ``name`` (``help``, ``description``, ... in ``kwargs``) whose
    ``run(args)`` returns the exit code; ``renamed``: see :class:`FieldFlags`.

    ``run``'s docstring is the command's text when ``kwargs`` give none: its first paragraph
    the one-line ``help`` of ``cltune --help``, the rest the ``description`` of ``cltune
    NAME --help``."""
    first, _, rest = inspect.cleandoc(run.__doc__ or "").partition("\n\n")
    kwargs.setdefault("help", " ".join(first.split()))
    kwargs.setdefault("description", " ".join(rest.split()) or None)
    p = sub.add_parser(name, **kwargs)
    p.set_defaults(run=run, field_flags=FieldFlags(p, renamed or {}))
    return p


# --------------------------------------------------------------------------- argparse types
_FIELD = "value"
"""The field name the types give plant.validation; the message then loses it (argparse
puts the flag in front)."""


def _argument_type(
    parse: Callable[[str], Any], check: Callable[[str, Any], Any], noun: str
) -> Callable[[str], Any]:
    """An argparse type: ``parse`` the text and ``check`` the value with plant.validation;
    its message is the rule's (``must be finite and > 0, got -1.0``), or ``expected <noun>,
    got '<text>'`` for a text that does not parse."""

    def convert(text: str) -> Any:
        try:
            value = parse(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {noun}, got {text!r}") from None
        try:
            return check(_FIELD, value)
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc).removeprefix(f"{_FIELD}: ")) from None

    return convert


finite_float = _argument_type(float, validation.real, "a real number")
"""argparse type: a finite real number."""
positive_float = _argument_type(float, validation.positive, "a real number")
"""argparse type: a finite real number > 0."""
probability = _argument_type(float, validation.probability, "a real number")
"""argparse type: a real number strictly between 0 and 1."""
voltage_limit = _argument_type(float, _voltage_limit, "a real number")
"""argparse type: a clamp [V] in (0, :data:`plant.parameters.VOLTAGE_LIMIT_MAX_V`]."""


@functools.cache
def bounded_float(lo: float, hi: float) -> Callable[[str], float]:
    """argparse type: a finite real number in [lo, hi]."""
    return _argument_type(float, functools.partial(validation.real, lo=lo, hi=hi), "a number")


@functools.cache
def whole_number(lo: int | None = None) -> Callable[[str], int]:
    """argparse type: a whole number >= ``lo`` (any whole number when ``lo`` is None)."""
    noun = "a whole number" + ("" if lo is None else f" >= {lo}")
    return _argument_type(int, functools.partial(validation.whole, lo=lo), noun)


# --------------------------------------------------------------------------- shared flags
def add_out(
    p: argparse.ArgumentParser | argparse._ArgumentGroup,
    default: str,
    *,
    metavar: str = "DIR",
    what: str = "output folder",
) -> None:
    """``--out`` (where the command writes; ``default`` says where when it is not given) and
    ``--quiet``: every command has both."""
    p.add_argument(
        "--out", type=Path, default=None, metavar=metavar, help=f"{what} (default: {default})"
    )
    p.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="no progress on stderr (without it: a bar with an ETA when stderr is a "
        "terminal, plus the progress lines; plain lines only in a log or a pipe); errors, "
        "warnings and the result still show",
    )


def add_gains(
    p: argparse.ArgumentParser | argparse._ArgumentGroup,
    help: str = "gains file (JSON)",
    *,
    alias: bool = False,
) -> None:
    """The gains file, a positional ``gains`` argument; with ``alias`` it may be left out
    and ``--gains FILE`` (deprecated, not in the help) still gives it: see
    :func:`gains_path`."""
    if not alias:
        p.add_argument("gains", type=Path, help=help)
        return
    p.add_argument("gains", type=Path, nargs="?", default=None, help=help)
    p.add_argument(
        "--gains",
        dest="gains_alias",
        type=Path,
        default=None,
        metavar="FILE",
        help=argparse.SUPPRESS,
    )


def gains_path(args: argparse.Namespace, *, required: bool) -> Path | None:
    """The gains file of a command with :func:`add_gains` ``alias``: the positional one, or
    the deprecated ``--gains FILE`` (one warning line on stderr); None when neither is given
    and it is not ``required``."""
    alias = getattr(args, "gains_alias", None)
    if alias is not None:
        if args.gains is not None:
            raise ConfigError(
                f"--gains: the gains file is given twice ({args.gains} and --gains {alias}); "
                "give it once, as the first argument"
            )
        quiet_print(
            f"cltune {args.command}: warning: --gains FILE is deprecated; give the gains file "
            f"as the first argument (cltune {args.command} {alias} ...)",
            file=sys.stderr,
        )
        return alias
    if args.gains is None and required:
        raise ConfigError(f"gains: a gains file is required (cltune {args.command} GAINS ...)")
    return args.gains


def add_whole(
    p: argparse.ArgumentParser | argparse._ArgumentGroup,
    flag: str,
    help: str,
    *,
    minimum: int | None,
    metavar: str = "N",
    default: int | None = None,
) -> None:
    """``flag N``: a whole number >= ``minimum`` (any whole number when None)."""
    p.add_argument(flag, type=whole_number(minimum), default=default, metavar=metavar, help=help)


def add_choice(
    p: argparse.ArgumentParser | argparse._ArgumentGroup,
    flag: str,
    choices: tuple[Any, ...],
    help: str,
    **kwargs: Any,
) -> None:
    """``flag {choices}``; its default is the first choice unless ``kwargs`` give one (or
    ``required``)."""
    if not kwargs.get("required"):
        kwargs.setdefault("default", choices[0])
    p.add_argument(flag, choices=choices, help=help, **kwargs)


def add_samples(
    p: argparse.ArgumentParser | argparse._ArgumentGroup,
    help: str,
    *,
    default: int | None,
    minimum: int,
) -> None:
    """``--samples N``: a whole number >= ``minimum``."""
    add_whole(p, "--samples", help, minimum=minimum, default=default)


def add_seed(
    p: argparse.ArgumentParser | argparse._ArgumentGroup,
    help: str,
    *,
    default: int | None = None,
    minimum: int | None = 0,
) -> None:
    """``--seed S``: a whole number >= ``minimum`` (any whole number when None)."""
    add_whole(p, "--seed", help, minimum=minimum, metavar="S", default=default)


# --------------------------------------------------------------------------- output folders
def default_out_dir(command: str) -> Path:
    """``runs/<command>-<local time>`` under the current folder (git-ignored)."""
    return Path("runs") / f"{command}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"


def check_out_dir(out: Path) -> Path:
    """Refuse an ``--out`` that cannot become a folder, before any work is done."""
    for parent in (out, *out.parents):
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"--out: {parent} exists and is not a folder")
            if not os.access(parent, os.W_OK):
                raise ConfigError(f"--out: {parent} is not writable")
            break
    return out


def check_out_file(
    path: Path,
    *,
    force: bool,
    ours: Callable[[Path], bool] | None = None,
    inputs: tuple[Path, ...] = (),
    flag: str = "--out",
) -> Path:
    """Refuse, before any work, an output file ``path`` that may not be written: a link or
    not a regular file (:func:`plant._io.check_target`, also with ``--force``), one of the
    command's ``inputs`` (also with ``--force``), or, without ``force``, an existing file
    (one the command may replace, ``ours``, excepted: identify's own parameters TOML).
    This is the policy of every command that writes one file (docs/design.md section 6)."""
    from plant._io import check_target

    check_target(path, flag)
    if not path.exists():
        return path
    for source in inputs:
        try:
            same = os.path.samefile(path, source)
        except OSError:
            same = False
        if same:
            raise ConfigError(f"{flag}: {path} is the input {source}; give another file")
    if force or (ours is not None and ours(path)):
        return path
    why = "exists" if ours is None else "exists and is not a file this command wrote"
    raise ConfigError(f"{flag}: {path} {why}; pass --force to replace it")


def out_folder(out: Path | None, command: str) -> Path:
    """The checked output folder: ``out``, or :func:`default_out_dir` of ``command``."""
    return check_out_dir(out or default_out_dir(command))


def make_out_dir(out: Path) -> None:
    """Create the output folder (and its parents)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out: cannot create folder {out} ({exc.strerror})") from None


# --------------------------------------------------------------------------- output text
def print_result(text: str, out: Path, note: str = "") -> None:
    """The command's result ``text`` and ``wrote <out>/<note>`` (:func:`print_wrote`), to
    stdout (a closed pipe drops the text, not the command's exit code: :func:`quiet_print`)."""
    quiet_print(text)
    print_wrote(f"{out}/{note}")


def print_wrote(what: Path | str, note: str = "") -> None:
    """The line ``wrote <what><note>`` that ends every command that writes, to stdout."""
    quiet_print(f"wrote {what}{note}")


def print_progress(msg: str) -> None:
    """A progress line, to stderr (stdout holds the result)."""
    quiet_print(msg, file=sys.stderr)


def progress_lines(args: argparse.Namespace) -> Callable[[str], None]:
    """Progress as plain lines on stderr (:func:`print_progress`), nothing with ``--quiet``."""
    return (lambda _msg: None) if getattr(args, "quiet", False) else print_progress


def quiet_print(text: str, *, file: Any = None) -> None:
    """``print(text)`` to ``file`` (stdout by default), flushed; a reader that closed the
    pipe (``cltune rig ... | head -1``) makes the stream go to /dev/null from then on
    instead of raising, so the work done and its exit code stand."""
    stream = sys.stdout if file is None else file
    try:
        print(text, file=stream, flush=True)
    except BrokenPipeError:
        drop_stream(stream)


def drop_stream(stream: Any) -> None:
    """Point ``stream``'s file descriptor at /dev/null (after a broken pipe: the interpreter's
    own flush at exit would raise again and make the exit code 120)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, stream.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):  # no descriptor (a test's capture)
        pass


def reporter(args: argparse.Namespace) -> Reporter:
    """The progress of a command (``progress=`` of the library): lines and, when stderr is
    a terminal, bars on stderr; nothing with ``--quiet``."""
    return Reporter(sys.stderr, quiet=bool(getattr(args, "quiet", False)))


METRIC_ROWS: tuple[tuple[str, str, str], ...] = (
    ("settling_time_s", "settling time (2% band)", "s"),
    ("overshoot_pct", "overshoot", "%"),
    ("peak_tip_deflection_deg", "peak tip deflection |alpha|", "deg"),
    ("peak_command_V", "peak commanded voltage", "V"),
    ("saturated_fraction", "fraction of time saturated", "-"),
    ("iae", "IAE of tip error", "rad s"),
    ("ise", "ISE of tip error", "rad^2 s"),
    ("itae", "ITAE of tip error", "rad s^2"),
)
"""Metric key, label and unit of each row of :func:`format_metrics`."""


def format_metrics(metrics: StepMetrics) -> str:
    """The metrics as an aligned text table."""
    d = metrics.to_dict()
    width = max(len(label) for _, label, _ in METRIC_ROWS)
    lines = [f"{'metric':<{width}}  {'value':>12}  unit", "-" * (width + 22)]
    for key, label, unit in METRIC_ROWS:
        v = d[key]
        text = "inf (not settled)" if v == math.inf else f"{v:12.4f}"
        lines.append(f"{label:<{width}}  {text:>12}  {unit}")
    return "\n".join(lines)
