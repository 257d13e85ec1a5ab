"""Small file helpers shared by every writer: atomic writes, never half-written files."""

from __future__ import annotations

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
    "read_bytes",
    "read_text",
    "read_toml",
]


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename.

    A crash or an exception leaves either the old file or the new one, never a partial file.
    """
    path = Path(path)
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
    path: str | os.PathLike[str],
    what: str,
    *,
    error: type[ConfigError] = ConfigError,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> str:
    """The UTF-8 text of the regular file ``path`` (at most ``max_bytes``), newlines
    translated to ``\\n`` as by ``open()``; a missing, special, oversized, unreadable or
    non-UTF-8 file raises ``error`` with one line naming the file and ``what`` it should be
    (see :func:`read_bytes`): ``"x.toml: config file is not UTF-8 text (byte 0xff at offset
    12)"``.
    """
    return decode_text(
        read_bytes(path, what, error=error, max_bytes=max_bytes), path, what, error=error
    )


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
