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
    "jit_available",
    "jit_function",
    "jit_options",
    "jit_workdir",
    "remove_jit_dir",
    "remove_stale_jit_dirs",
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


@cache
def _jit_dir() -> str:
    """This process's JIT folder: removed at exit (also after Ctrl-C or a stop signal, which
    end ``cltune`` through its exit path); those of processes that died without one (``kill
    -9``) are removed by the next process that makes its own (:func:`remove_stale_jit_dirs`)."""
    remove_stale_jit_dirs()
    path = tempfile.mkdtemp(prefix=f"{JIT_PREFIX}{os.getpid()}-")
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


def remove_jit_dir() -> None:
    """Remove this process's JIT folder now, if it made one (for an exit that skips the
    ``atexit`` functions: ``cltune`` after a stop signal)."""
    if _jit_dir.cache_info().currsize:
        shutil.rmtree(_jit_dir(), ignore_errors=True)


def remove_stale_jit_dirs(tmp: str | None = None) -> list[str]:
    """Remove the JIT folders in ``tmp`` (default: the temp dir) of this user whose process
    is gone; returns the folders removed. A folder without a process id in its name (cltune
    before 2026-12-22) is left alone."""
    tmp = tempfile.gettempdir() if tmp is None else tmp
    removed = []
    try:
        entries = list(os.scandir(tmp))
    except OSError:
        return removed
    for entry in entries:
        pid_text = entry.name.removeprefix(JIT_PREFIX).partition("-")[0]
        if not entry.name.startswith(JIT_PREFIX) or not pid_text.isdigit():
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
