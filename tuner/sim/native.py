"""Compiling CasADi functions to C, with a working fallback.

Three ways, all needing a C compiler (:func:`c_compiler`, the one place that picks it):
CasADi's own JIT for the solvers' functions (``jit=True``: :func:`jit_options`);
:func:`jit_function`: CasADi generates the C code of a Function, :func:`cached_build` builds
it and ``casadi.external`` loads it; and :class:`CompiledFunction`: the same build, called
through ctypes row by row, writing straight into numpy arrays (the closed loop's records,
:mod:`tuner.sim.closed_loop`). :func:`jit_available` probes for a compiler once; without
one, :func:`jit_function` returns the uncompiled (virtual-machine) function and
:func:`compiled_function` None, so every caller works on a machine without a compiler, only
slower.

Compiled code is cached across runs (:func:`cached_build`): each shared library is stored in
:func:`cache_dir` (``$CLTUNE_CACHE_DIR``, else ``$XDG_CACHE_HOME/cltune``, else
``~/.cache/cltune``) under a name keyed by a hash of its C source, the compiler and the
flags, next to a stamp holding the hash of the library's bytes. A library is loaded only
when it is a regular file of this user (not a link) whose bytes match its stamp; anything
else is rebuilt and replaced atomically (temporary file + ``os.replace``). An unwritable
cache folder, or one that group or others may write in, builds in a private scratch folder
instead, as before.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import hashlib
import os
import shutil
import stat
import subprocess
import tempfile
from collections.abc import Iterator, Sequence
from functools import cache
from typing import Any

import casadi as ca
import numpy as np

from plant._io import CACHE_VARIABLE, private_cache_folder
from plant._io import cache_dir as _cache_folder
from plant.errors import SolverError

__all__ = [
    "CACHE_VARIABLE",
    "JIT_PREFIX",
    "NATIVE_PREFIX",
    "SCRATCH_PREFIXES",
    "CompiledFunction",
    "c_compiler",
    "cache_dir",
    "cached_build",
    "cached_library",
    "compile_shared",
    "compiled_function",
    "jit_available",
    "jit_function",
    "jit_options",
    "jit_workdir",
    "remove_scratch_dirs",
    "remove_stale_jit_dirs",
    "scratch_dir",
]


def c_compiler() -> str | None:
    """The C compiler: ``$CC``, else ``gcc``, else ``cc`` on the PATH; None without one."""
    return os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")


def compile_shared(
    src: str, lib: str, flags: Sequence[str] = (), *, timeout: float = 300, check: bool = True
) -> subprocess.CompletedProcess[bytes]:
    """Build the shared library ``lib`` from the C file ``src`` with :func:`c_compiler`
    (``cc [flags] -shared -fPIC -o lib src``); raises OSError without a compiler and, with
    ``check``, CalledProcessError when it fails."""
    cc = c_compiler()
    if not cc:
        raise OSError("no C compiler ($CC, gcc or cc)")
    return subprocess.run(
        [cc, *flags, "-shared", "-fPIC", "-o", lib, src],
        capture_output=True,
        timeout=timeout,
        check=check,
    )


@cache
def jit_available() -> bool:
    """True when a C compiler can build a shared library here (CasADi's JIT needs one)."""
    if not c_compiler():
        return False
    with tempfile.TemporaryDirectory() as d:
        src = os.path.join(d, "t.c")
        with open(src, "w") as fh:
            fh.write("int f(void){return 1;}\n")
        try:
            r = compile_shared(src, os.path.join(d, "t.so"), timeout=60, check=False)
        except (OSError, subprocess.SubprocessError):
            return False
        return r.returncode == 0


BUILD_FLAGS = ("-O2",)
"""The compiler flags of every cached library: no machine-specific flags, so every machine
computes the same numbers."""


def cache_dir() -> str:
    """The folder of cached compiled code: cltune's cache folder across runs
    (:func:`plant._io.cache_dir`: ``$CLTUNE_CACHE_DIR``, else ``$XDG_CACHE_HOME/cltune``, else
    ``~/.cache/cltune``)."""
    return str(_cache_folder())


@cache
def _compiler_identity(cc: str) -> str:
    """The compiler's path and first line of ``--version`` (part of every cache key)."""
    try:
        r = subprocess.run([cc, "--version"], capture_output=True, timeout=60, check=False)
        first = r.stdout.decode("utf-8", "replace").partition("\n")[0]
    except (OSError, subprocess.SubprocessError):
        first = ""
    return f"{shutil.which(cc) or cc}|{first}"


def _digest(path: str) -> str:
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


def _valid_cached(lib: str, stamp: str) -> bool:
    """Whether ``lib`` may be loaded: a regular file of this user (not a link) whose bytes
    hash to the content of its ``stamp`` (so a truncated, corrupt or foreign file is not)."""
    try:
        st = os.lstat(lib)
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
            return False
        if not stat.S_ISREG(os.lstat(stamp).st_mode):
            return False
        with open(stamp, encoding="ascii") as fh:
            expected = fh.read().strip()
        return expected == _digest(lib)
    except (OSError, UnicodeDecodeError):
        return False


def cached_build(source: str, name: str, flags: Sequence[str] = BUILD_FLAGS) -> str | None:
    """The path of a shared library built from the C ``source`` with ``flags``.

    From the cache (:func:`cache_dir`) when a valid copy is there (no compiler call), else
    compiled and stored there atomically; when the cache folder cannot be written, or is not
    private to this user (group or others may write in it), compiled in a new
    :func:`scratch_dir`. None when no C compiler works or the
    build fails.
    """
    cc = c_compiler()
    if not cc or not jit_available():
        return None
    flags = tuple(flags)
    ident = "\0".join([source, _compiler_identity(cc), *flags, os.uname().machine])
    key = hashlib.sha256(ident.encode("utf-8")).hexdigest()[:32]
    folder = cache_dir()
    lib = os.path.join(folder, f"{name}-{key}.so")
    stamp = lib + ".sha256"
    try:
        if private_cache_folder() is not None:
            if _valid_cached(lib, stamp):
                return lib
            _build_into(source, name, flags, folder, lib, stamp)
            return lib
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        where = scratch_dir(NATIVE_PREFIX)
        out = os.path.join(where, f"{name}.so")
        _compile_source(source, name, flags, where, out)
        return out
    except (OSError, subprocess.SubprocessError):
        return None


def _compile_source(source: str, name: str, flags: Sequence[str], folder: str, out: str) -> None:
    """Compile ``source`` to ``out`` through a private temporary folder in ``folder``."""
    with tempfile.TemporaryDirectory(prefix=f".{name}-", dir=folder) as tmp:
        src = os.path.join(tmp, f"{name}.c")
        with open(src, "w", encoding="utf-8") as fh:
            fh.write(source)
        compile_shared(src, out, flags)


def _build_into(
    source: str, name: str, flags: Sequence[str], folder: str, lib: str, stamp: str
) -> None:
    """Build ``lib`` and its ``stamp`` in the cache ``folder``: each written to a temporary
    file there and renamed into place (a link in the way is removed first, never written
    through; a folder in the way makes the rename fail: :func:`cached_build` then builds
    in a private folder)."""
    fd, tmp_lib = tempfile.mkstemp(prefix=f".{name}-", suffix=".so", dir=folder)
    os.close(fd)
    fd, tmp_stamp = tempfile.mkstemp(prefix=f".{name}-", suffix=".sha256", dir=folder)
    try:
        _compile_source(source, name, flags, folder, tmp_lib)
        os.chmod(tmp_lib, 0o700)  # the linker's mode follows the umask: nobody else may write
        with os.fdopen(fd, "w", encoding="ascii") as fh:
            fh.write(_digest(tmp_lib) + "\n")
        for path in (lib, stamp):
            with contextlib.suppress(FileNotFoundError):
                if stat.S_ISLNK(os.lstat(path).st_mode):
                    os.unlink(path)  # a link is removed, never written through
        os.replace(tmp_lib, lib)
        os.replace(tmp_stamp, stamp)
    finally:
        for tmp in (tmp_lib, tmp_stamp):
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def cached_library(
    source: str, name: str, flags: Sequence[str] = BUILD_FLAGS
) -> ctypes.CDLL | None:
    """The C ``source`` built with ``flags`` (:func:`cached_build`) and loaded with ctypes;
    None without a working compiler."""
    path = cached_build(source, name, flags=flags)
    if path is None:
        return None
    try:
        return ctypes.CDLL(path)
    except OSError:
        return None


def casadi_source(fn: ca.Function) -> str:
    """The C code CasADi generates for ``fn`` (what :class:`CompiledFunction` builds)."""
    gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    gen.add(fn)
    return gen.dump()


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
NATIVE_PREFIX = "cltune-native-"
"""The private folders of :func:`compiled_function` (the compiled closed loop)."""
SCRATCH_PREFIXES = (JIT_PREFIX, NATIVE_PREFIX)
"""The prefixes of every private folder :func:`scratch_dir` makes."""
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
    """``f`` compiled to C when possible (built once and cached across runs,
    :func:`cached_build`, loaded with ``casadi.external``), else ``f`` itself."""
    if not jit_available():
        return f
    args = [ca.MX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    try:
        outs = f.call(args)  # a list even for one output (f(*args) would not be)
        wrapped = ca.Function(name, args, outs, f.name_in(), f.name_out())
        path = cached_build(casadi_source(wrapped), name)
        return f if path is None else ca.external(name, path)
    except RuntimeError:
        return f


class CompiledFunction:
    """A CasADi Function compiled to a shared library and called through ctypes.

    CasADi's own JIT returns ``DM`` objects whose conversion to numpy costs more than the
    integration for long records (about 60 ns per number). Here CasADi generates the C code
    of the function, :func:`cached_build` builds it once (``-O2``, no machine-specific flags,
    so every machine computes the same numbers; cached across runs) and each call writes its
    first output straight into a numpy array. Work arrays are allocated per call, so threads
    may call concurrently (ctypes releases the GIL during the call).
    """

    def __init__(self, fn: ca.Function) -> None:
        name = fn.name()
        lib_path = cached_build(casadi_source(fn), name)
        if lib_path is None:
            raise OSError(f"{name}: no C compiler could build it")
        self._lib = ctypes.CDLL(lib_path)
        self._fn = getattr(self._lib, name)
        ci = ctypes.c_longlong  # casadi_int
        sizes = [ci() for _ in range(4)]
        getattr(self._lib, f"{name}_work")(*[ctypes.byref(s) for s in sizes])
        self.sz_arg, self.sz_res, self.sz_iw, self.sz_w = (max(int(s.value), 1) for s in sizes)
        self.shape_out = (fn.size1_out(0), fn.size2_out(0))
        self.name = name

    def rows(self, varying: Sequence[np.ndarray], fixed: Sequence[float]) -> np.ndarray:
        """The first output for each row i: inputs ``varying[j][i]`` first, then the scalars
        ``fixed``; shape (n, n_cols, n_rows) (CasADi's column-major order)."""
        dp = ctypes.POINTER(ctypes.c_double)
        varying = [np.ascontiguousarray(v, dtype=float) for v in varying]
        scalars = np.array(fixed, dtype=float)
        n = varying[0].shape[0]
        rows, cols = self.shape_out
        out = np.empty((n, cols, rows))
        arg = (dp * self.sz_arg)()
        res = (dp * self.sz_res)()
        iw = (ctypes.c_longlong * self.sz_iw)()
        w = np.zeros(self.sz_w)
        w_ptr = w.ctypes.data_as(dp)
        for j in range(scalars.size):
            arg[len(varying) + j] = scalars[j:].ctypes.data_as(dp)
        for i in range(n):
            for j, v in enumerate(varying):
                arg[j] = v[i].ctypes.data_as(dp)
            res[0] = out[i].ctypes.data_as(dp)
            if self._fn(arg, res, iw, w_ptr, 0) != 0:
                raise SolverError(f"compiled {self.name}: evaluation failed for row {i}")
        return out


def compiled_function(fn: ca.Function) -> CompiledFunction | None:
    """``fn`` as a :class:`CompiledFunction` (from the cache, or built there; in a private
    folder, :data:`NATIVE_PREFIX`, when the cache cannot be written); None when no C compiler
    works (callers then use CasADi's virtual machine)."""
    if not jit_available():
        return None
    try:
        return CompiledFunction(fn)
    except (OSError, subprocess.SubprocessError, AttributeError):
        return None
