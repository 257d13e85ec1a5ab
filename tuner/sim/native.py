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

__all__ = ["jit_available", "jit_function", "jit_options", "jit_workdir"]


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


@cache
def _jit_dir() -> str:
    path = tempfile.mkdtemp(prefix="cltune-jit-")
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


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
