"""Compiled code cached across runs (tuner.sim.native.cached_build, issue 23 item 3).

A second build of the same source loads the cached library without calling the compiler; a
corrupt, foreign or linked file in the cache is rebuilt, never loaded; an unwritable cache
folder and a missing compiler still give working code (a private build, or the fallback).
"""

from __future__ import annotations

import ctypes
import os

import casadi as ca
import numpy as np
import pytest
from _shared import STEP, V_MAX

from tuner.sim import native, sampled_kernel
from tuner.sim.sampled_loop import LoopModel, discretise, nominal_scenario, simulate_sampled

SOURCE = "int answer(void) { return 42; }\n"

needs_compiler = pytest.mark.skipif(not native.jit_available(), reason="no C compiler")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A fresh cache folder, and a count of the compiler calls."""
    folder = tmp_path / "cache"
    monkeypatch.setenv(native.CACHE_VARIABLE, str(folder))
    calls: list[str] = []
    real = native.compile_shared

    def counting(src, lib, flags=(), **kw):
        calls.append(lib)
        return real(src, lib, flags, **kw)

    monkeypatch.setattr(native, "compile_shared", counting)
    return folder, calls


def _answer(path: str) -> int:
    return ctypes.CDLL(path).answer()


@needs_compiler
def test_second_build_hits_the_cache_without_a_compiler_call(cache) -> None:
    folder, calls = cache
    first = native.cached_build(SOURCE, "answer")
    assert len(calls) == 1 and os.path.dirname(first) == str(folder)
    assert _answer(first) == 42
    assert native.cached_build(SOURCE, "answer") == first
    assert len(calls) == 1  # loaded from the cache
    # another source, or other flags, is another library
    other = native.cached_build(SOURCE.replace("42", "43"), "answer")
    flagged = native.cached_build(SOURCE, "answer", flags=("-O3",))
    assert len({first, other, flagged}) == 3 and len(calls) == 3
    assert not [p for p in os.listdir(folder) if p.startswith(".")]  # no temporary left


@needs_compiler
@pytest.mark.parametrize("damage", ["corrupt", "stamp", "symlink", "folder"])
def test_a_damaged_cache_entry_is_rebuilt_not_loaded(cache, tmp_path, damage) -> None:
    _, calls = cache
    lib = native.cached_build(SOURCE, "answer")
    stamp = lib + ".sha256"
    elsewhere = tmp_path / "foreign.so"
    elsewhere.write_bytes(b"not a library")
    if damage == "corrupt":
        with open(lib, "r+b") as fh:
            fh.write(b"\0garbage")
    elif damage == "stamp":
        os.unlink(stamp)
    elif damage == "symlink":
        os.unlink(lib)
        os.symlink(elsewhere, lib)
    else:
        os.unlink(lib)
        os.mkdir(lib)
    again = native.cached_build(SOURCE, "answer")
    assert len(calls) >= 2  # compiled again
    if damage == "folder":  # never removed: built in a private folder instead
        assert again != lib and os.path.isdir(lib)
    else:
        assert again == lib
    assert os.path.isfile(again) and not os.path.islink(again)
    assert _answer(again) == 42
    assert elsewhere.read_bytes() == b"not a library"  # never written through the link


@needs_compiler
def test_an_unwritable_cache_folder_still_builds(tmp_path, monkeypatch) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder should be")
    monkeypatch.setenv(native.CACHE_VARIABLE, str(blocker / "cache"))
    lib = native.cached_build(SOURCE, "answer")
    assert lib is not None and not lib.startswith(str(blocker))
    assert _answer(lib) == 42


@needs_compiler
def test_a_cache_folder_others_may_write_is_not_used(cache) -> None:
    folder, calls = cache
    lib = native.cached_build(SOURCE, "answer")
    os.chmod(folder, 0o777)
    again = native.cached_build(SOURCE, "answer")
    assert again != lib and not again.startswith(str(folder)) and len(calls) == 2
    assert _answer(again) == 42


def test_default_cache_folder_follows_xdg(monkeypatch, tmp_path) -> None:
    monkeypatch.delenv(native.CACHE_VARIABLE, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert native.cache_dir() == str(tmp_path / "cltune")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert native.cache_dir() == str(tmp_path / ".cache" / "cltune")
    monkeypatch.setenv(native.CACHE_VARIABLE, str(tmp_path / "mine"))
    assert native.cache_dir() == str(tmp_path / "mine")


@needs_compiler
def test_jit_function_is_loaded_from_the_cache_on_the_second_build(cache) -> None:
    _, calls = cache
    x = ca.SX.sym("x", 2)
    f = ca.Function("cached_square", [x], [x * x + 1])
    g1 = native.jit_function(f, "cached_square")
    g2 = native.jit_function(f, "cached_square")
    assert len(calls) == 1
    for g in (g1, g2):
        np.testing.assert_allclose(np.asarray(g([2.0, 3.0])).ravel(), [5.0, 10.0], rtol=0)


def test_without_a_compiler_everything_falls_back(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv(native.CACHE_VARIABLE, str(tmp_path / "cache"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    native.jit_available.cache_clear()
    sampled_kernel.native_kernel.cache_clear()
    try:
        assert not native.jit_available()
        assert native.cached_build(SOURCE, "answer") is None
        x = ca.SX.sym("x")
        f = ca.Function("plain", [x], [2 * x])
        assert native.jit_function(f, "plain") is f
        assert native.compiled_function(f) is None
        plants = discretise([nominal_scenario()], LoopModel())
        assert sampled_kernel.native_kernel(plants.n_states) is None
        rec = simulate_sampled(
            [1.0, -1.0, 0.1, 0.1], plants, theta_d=STEP, duration=0.1, v_max=V_MAX
        )
        assert np.isfinite(rec.tip).all() and rec.tip.shape == (1, 101)
    finally:
        monkeypatch.undo()
        native.jit_available.cache_clear()
        sampled_kernel.native_kernel.cache_clear()
    assert not os.path.exists(tmp_path / "cache")
