"""Small file helpers shared by every writer: atomic writes, never half-written files."""

from __future__ import annotations

import errno
import json
import os
import stat
import tempfile
import tomllib
from pathlib import Path
from typing import Any

from plant.errors import ConfigError

__all__ = [
    "DEFAULT_MAX_BYTES",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "check_target",
    "open_for_writing",
    "read_bytes",
    "read_text",
    "read_toml",
]


def check_target(path: str | os.PathLike[str], field: str | None = None) -> Path:
    """Refuse an output ``path`` that exists and is not a regular file, or is a symbolic link.

    The one check of every cltune writer (:func:`atomic_write_bytes`, :func:`open_for_writing`)
    and of the command line before any work: a device, FIFO, socket or folder is never
    replaced (as root, ``os.replace`` onto ``/dev/null`` would swap the device node for a
    file), and no file is written through a link (a link planted at ``out/log.csv`` would
    send the write to whatever it names). The message is one line that starts with
    ``field`` when given (``"out: runs/x/log.csv is a symbolic link; ..."``), else with the
    path. Returns ``path``.
    """
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return path
    except (OSError, ValueError) as exc:  # a NUL in the name, a folder we may not search
        raise ConfigError(f"{_named(path, field)}: cannot be written ({exc})") from None
    if stat.S_ISLNK(st.st_mode):
        raise ConfigError(
            f"{_named(path, field)} is a symbolic link; cltune does not write through links: "
            "remove it or give another path"
        )
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(
            f"{_named(path, field)} exists and is {_kind(st.st_mode)}; cltune replaces only "
            "regular files: give another path"
        )
    return path


def _named(path: Path, field: str | None) -> str:
    return f"{field}: {path}" if field else str(path)


def open_for_writing(path: str | os.PathLike[str], *, truncate: bool = True) -> int:
    """A file descriptor of ``path`` opened for reading and writing: created (mode 0666 less
    the umask), or an existing regular file (truncated with ``truncate``), never a link or
    anything else (:func:`check_target`; ``O_NOFOLLOW`` and a check of what was opened
    close the gap between the check and the open). For files written in place while a run
    goes (a rig's streamed log, a simulated board's record), where a rename cannot be used.

    Raises
    ------
    ConfigError
        ``path`` is a link or not a regular file.
    OSError
        It cannot be created or opened.
    """
    path = check_target(path)
    flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags | getattr(os, "O_NONBLOCK", 0), 0o666)
    except OSError as exc:
        if exc.errno == errno.ELOOP:  # a link planted after the check
            check_target(path)
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(
                f"{path} exists and is {_kind(st.st_mode)}; cltune replaces only regular files: "
                "give another path"
            )
        os.set_blocking(fd, True)
        if truncate:
            os.ftruncate(fd, 0)
    except BaseException:
        os.close(fd)
        raise
    return fd


CACHE_VARIABLE = "CLTUNE_CACHE_DIR"
"""Environment variable naming cltune's cache folder (:func:`cache_dir`)."""


def cache_dir() -> Path:
    """cltune's cache folder across runs: ``$CLTUNE_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/cltune``, else ``~/.cache/cltune`` (not created here)."""
    if os.environ.get(CACHE_VARIABLE):
        return Path(os.environ[CACHE_VARIABLE])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "cltune"


def private_cache_folder(*parts: str) -> Path | None:
    """The folder ``cache_dir() / parts...``, created with mode 0700 where missing, when it and
    the cache folder are this user's and nobody else may write in them; else None (what is
    stored there steers cltune - compiled libraries, sample points - so a folder another user
    could write is never used)."""
    folder = cache_dir()
    try:
        os.makedirs(folder.joinpath(*parts), mode=0o700, exist_ok=True)
        for f in (folder, folder.joinpath(*parts)):
            st = os.lstat(f)
            if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
                return None
    except OSError:
        return None
    return folder.joinpath(*parts)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename.

    A crash or an exception leaves either the old file or the new one, never a partial file.
    An existing ``path`` that is a link or not a regular file is refused
    (:func:`check_target`, a :class:`~plant.errors.ConfigError`): the rename would replace
    the link or the device node itself.
    """
    path = check_target(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file 0600; give it the mode a plain open() would have
        os.chmod(tmp, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Atomically write UTF-8 ``text`` to ``path``."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Atomically write ``obj`` as indented JSON (``inf`` written as the string "inf")."""
    return atomic_write_text(path, json.dumps(_json_safe(obj), indent=2) + "\n")


def _json_safe(obj: Any) -> Any:
    """Replace non-finite floats by strings so the file stays strict JSON."""
    if isinstance(obj, float):
        if obj != obj:
            return "nan"
        if obj in (float("inf"), float("-inf")):
            return "inf" if obj > 0 else "-inf"
        return obj
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalar
        return _json_safe(obj.item())
    return obj


DEFAULT_MAX_BYTES = 64 * 2**20
"""Largest file :func:`read_text` reads unless told otherwise [bytes] (64 MiB: a gains file or
config is a few KiB; a simulated rig log at 1 kHz measured 170 kB per second of run, so this
holds about 6.5 minutes of log)."""


def read_bytes(
    path: str | os.PathLike[str],
    what: str,
    *,
    error: type[ConfigError] = ConfigError,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> bytes:
    """The bytes of the regular file ``path``, at most ``max_bytes`` of them.

    The file is checked with ``os.stat`` before it is opened and opened non-blocking, so a
    FIFO never blocks and a device (a symlink to ``/dev/zero``) is never read; at most
    ``max_bytes + 1`` bytes are read, so a file that grows while it is read cannot exhaust
    memory. Every refusal raises ``error`` with one line naming the file, ``what`` it should
    be (``"gains file"``, ``"rig log"``) and the rule.
    """
    path = Path(path)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        st = os.stat(path)
        _check_regular(path, st, what, error, max_bytes)  # before open: a FIFO never blocks
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except OSError as exc:
        raise error(f"{path}: cannot read {what} ({exc.strerror})") from None
    except ConfigError:  # the refusal of _check_regular, as it is
        raise
    except ValueError as exc:  # a NUL in the name (a string from a config file)
        raise error(f"{str(path)!r}: cannot read {what} ({exc})") from None
    try:
        with os.fdopen(fd, "rb") as fh:
            # replaced between stat and open: judge what was opened
            _check_regular(path, os.fstat(fh.fileno()), what, error, max_bytes)
            data = fh.read(max_bytes + 1)
    except OSError as exc:
        raise error(f"{path}: cannot read {what} ({exc.strerror})") from None
    if len(data) > max_bytes:
        raise error(_too_large(path, what, max_bytes, f"more than {len(data) - 1} bytes"))
    return data


def _check_regular(
    path: Path, st: os.stat_result, what: str, error: type[ConfigError], max_bytes: int
) -> None:
    """Refuse anything but a regular file of at most ``max_bytes``."""
    if not stat.S_ISREG(st.st_mode):
        target = os.path.realpath(path)
        via = f" ({target})" if target != os.path.abspath(path) else ""
        raise error(
            f"{path}: cannot read {what}: expected a regular file, got {_kind(st.st_mode)}{via}"
        )
    if st.st_size > max_bytes:
        raise error(_too_large(path, what, max_bytes, f"{st.st_size} bytes"))


def _too_large(path: Path, what: str, max_bytes: int, size: str) -> str:
    return (
        f"{path}: {what} must be at most {max_bytes} bytes ({max_bytes / 2**20:g} MiB), got {size}"
    )


def _kind(mode: int) -> str:
    """What a file that is not regular is, in words."""
    kinds = (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    )
    return next((name for test, name in kinds if test(mode)), "a special file")


def read_text(
    path: str | os.PathLike[str], what: str, *, max_bytes: int = DEFAULT_MAX_BYTES
) -> str:
    """The UTF-8 text of the regular file ``path`` (at most ``max_bytes``), newlines
    translated to ``\\n`` as by ``open()``; a missing, special, oversized, unreadable or
    non-UTF-8 file raises :class:`ConfigError` with one line naming the file and ``what`` it
    should be (see :func:`read_bytes`): ``"x.toml: config file is not UTF-8 text (byte 0xff at
    offset 12)"``.
    """
    return decode_text(read_bytes(path, what, max_bytes=max_bytes), path, what)


def decode_text(
    data: bytes, path: str | os.PathLike[str], what: str, *, error: type[ConfigError] = ConfigError
) -> str:
    """``data`` (read from ``path``) as UTF-8 text with newlines translated to ``\\n``, as
    :func:`read_text` gives it; ``error`` names the file when it is not UTF-8."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(
            f"{path}: {what} is not UTF-8 text "
            f"(byte 0x{exc.object[exc.start]:02x} at offset {exc.start})"
        ) from None
    return text.replace("\r\n", "\n").replace("\r", "\n")


def read_toml(
    path: str | os.PathLike[str], what: str, *, max_bytes: int = DEFAULT_MAX_BYTES
) -> dict[str, Any]:
    """The TOML document in ``path`` (errors as :func:`read_text`, or not valid TOML)."""
    text = read_text(path, what, max_bytes=max_bytes)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: {what} is not valid TOML ({exc})") from None
