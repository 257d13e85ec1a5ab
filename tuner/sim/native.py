"""CasADi JIT compilation with a working fallback.

CasADi can compile a ``casadi.Function`` to C and load it (``jit=True``); that needs a C
compiler. :func:`jit_available` probes for one once; :func:`jit_function` compiles when it
can and returns the uncompiled (virtual-machine) function otherwise, so every caller works
on a machine without a compiler, only slower.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from functools import cache
from typing import Any

import casadi as ca

__all__ = [
    "JIT_PREFIX",
    "SCRATCH_PREFIXES",
    "jit_available",
    "jit_function",
    "jit_options",
    "jit_workdir",
    "remove_scratch_dirs",
    "remove_stale_jit_dirs",
    "scratch_dir",
]


@cache
def jit_available() -> bool:
    """True when a C compiler can build a shared library here (CasADi's JIT needs one)."""
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if not cc:
        return False
    with tempfile.TemporaryDirectory() as d:
        src = os.path.join(d, "t.c")
        with open(src, "w") as fh:
            fh.write("int f(void){return 1;}\n")
        try:
            r = subprocess.run(
                [cc, "-shared", "-fPIC", "-o", os.path.join(d, "t.so"), src],
                capture_output=True,
                timeout=60,
                check=False,
            )
        except (OSError, subprocess.SubprocessError):
            return False
        return r.returncode == 0


def jit_options() -> dict[str, Any]:
    """Options that make CasADi compile a Function (or an nlpsol's functions) with -O2.

    Build such functions inside :func:`jit_workdir`: CasADi writes generated sources to the
    working directory, and cltune keeps them out of the user's folder.
    """
    return {
        "jit": True,
        "compiler": "shell",
        "jit_options": {
            "flags": ["-O2"],
            "verbose": False,
            "directory": _jit_dir(),
            "cleanup": False,
        },
        "jit_cleanup": False,  # the whole private folder is removed at exit instead
    }


JIT_PREFIX = "cltune-jit-"
"""The private JIT folders in the temp dir: ``cltune-jit-<pid>-<random>``."""
SCRATCH_PREFIXES = (JIT_PREFIX, "cltune-native-")
"""The prefixes of every private folder :func:`scratch_dir` makes (``cltune-native-``: the
compiled closed loop of :mod:`tuner.sim.closed_loop`)."""
_SCRATCH: list[str] = []
"""This process's private folders."""


def scratch_dir(prefix: str) -> str:
    """A new private folder ``<prefix><pid>-<random>`` in the temp dir (``prefix`` one of
    :data:`SCRATCH_PREFIXES`), removed at exit (also after Ctrl-C or a stop signal, which
    end ``cltune`` through :func:`remove_scratch_dirs`); those of processes that died without
    an exit (``kill -9``) are removed by the next process that makes one
    (:func:`remove_stale_jit_dirs`)."""
    remove_stale_jit_dirs()
    path = tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}-")
    _SCRATCH.append(path)
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


@cache
def _jit_dir() -> str:
    """This process's JIT folder (:func:`scratch_dir`)."""
    return scratch_dir(JIT_PREFIX)


def remove_scratch_dirs() -> None:
    """Remove this process's private folders now (for an exit that skips the ``atexit``
    functions: ``cltune`` after a stop signal)."""
    for path in _SCRATCH:
        shutil.rmtree(path, ignore_errors=True)


def remove_stale_jit_dirs(tmp: str | None = None) -> list[str]:
    """Remove the private folders (:data:`SCRATCH_PREFIXES`) in ``tmp`` (default: the temp
    dir) of this user whose process is gone; returns the folders removed. A folder without a
    process id in its name (cltune before 2026-12-22) is left alone."""
    tmp = tempfile.gettempdir() if tmp is None else tmp
    removed = []
    try:
        entries = list(os.scandir(tmp))
    except OSError:
        return removed
    for entry in entries:
        prefix = next((p for p in SCRATCH_PREFIXES if entry.name.startswith(p)), None)
        pid_text = entry.name.removeprefix(prefix or "").partition("-")[0]
        if prefix is None or not pid_text.isdigit():
            continue
        try:
            if not entry.is_dir(follow_symlinks=False) or entry.stat().st_uid != os.getuid():
                continue
        except OSError:
            continue
        if _alive(int(pid_text)):
            continue
        shutil.rmtree(entry.path, ignore_errors=True)
        removed.append(entry.path)
    return removed


def _alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (one of another user counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


@contextlib.contextmanager
def jit_workdir() -> Iterator[None]:
    """Run the block with the private JIT folder as working directory (not thread-safe)."""
    here = os.getcwd()
    os.chdir(_jit_dir())
    try:
        yield
    finally:
        os.chdir(here)


def jit_function(f: ca.Function, name: str) -> ca.Function:
    """``f`` wrapped and JIT-compiled when possible, else ``f`` itself."""
    if not jit_available():
        return f
    args = [ca.MX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    try:
        with jit_workdir():
            outs = f.call(args)  # a list even for one output (f(*args) would not be)
            return ca.Function(name, args, outs, f.name_in(), f.name_out(), jit_options())
    except RuntimeError:
        return f
