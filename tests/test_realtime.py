"""raise_priority / restore_priority (tuner/hardware/realtime.py): never raising, reporting
what the operating system allowed, and undoing exactly that."""

from __future__ import annotations

import ctypes
import errno
import os

import pytest

from tuner.hardware import realtime


class FakeLibc:
    """mlockall / munlockall that succeed or fail with an errno, and record their calls."""

    def __init__(self, fail_with: int | None = None) -> None:
        self.fail_with = fail_with
        self.calls: list[tuple] = []

    def _result(self) -> int:
        if self.fail_with is None:
            return 0
        ctypes.set_errno(self.fail_with)
        return -1

    def mlockall(self, flags: int) -> int:
        self.calls.append(("mlockall", flags))
        return self._result()

    def munlockall(self) -> int:
        self.calls.append(("munlockall",))
        return self._result()


@pytest.fixture
def scheduler(monkeypatch):
    """os.sched_* on a recorded fake policy (the test process's own is never changed)."""
    state = {"policy": os.SCHED_OTHER, "priority": 0, "calls": [], "refuse": False}

    def setscheduler(pid, policy, param):
        state["calls"].append((pid, policy, param.sched_priority))
        if state["refuse"]:
            raise PermissionError(errno.EPERM, "Operation not permitted")
        state["policy"], state["priority"] = policy, param.sched_priority

    monkeypatch.setattr(os, "sched_setscheduler", setscheduler)
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: state["policy"])
    monkeypatch.setattr(os, "sched_getparam", lambda pid: os.sched_param(state["priority"]))
    return state


def test_without_the_privilege_both_fail_cleanly(scheduler, monkeypatch):
    scheduler["refuse"] = True
    libc = FakeLibc(fail_with=errno.EPERM)
    monkeypatch.setattr(realtime, "_libc", lambda: libc)
    saved = realtime.raise_priority()
    assert saved == {
        "sched_fifo": False,
        "sched_fifo_priority": 80,
        "sched_fifo_error": "PermissionError: [Errno 1] Operation not permitted",
        "memory_locked": False,
        "memory_lock_error": "PermissionError: [Errno 1] Operation not permitted",
        "previous_policy": os.SCHED_OTHER,
        "previous_priority": 0,
    }
    assert scheduler["calls"] == [(0, os.SCHED_FIFO, 80)]
    assert libc.calls == [("mlockall", 1 | 2)]  # MCL_CURRENT | MCL_FUTURE
    # Nothing was done, so nothing is undone.
    assert realtime.restore_priority(saved) == {
        "sched_restored": False,
        "sched_restore_error": None,
        "memory_unlocked": False,
        "memory_unlock_error": None,
    }
    assert len(scheduler["calls"]) == 1 and len(libc.calls) == 1


def test_success_is_reported_and_restored(scheduler, monkeypatch):
    libc = FakeLibc()
    monkeypatch.setattr(realtime, "_libc", lambda: libc)
    scheduler["policy"], scheduler["priority"] = os.SCHED_BATCH, 0
    saved = realtime.raise_priority(42)
    assert saved["sched_fifo"] and saved["memory_locked"]
    assert saved["sched_fifo_error"] is None and saved["memory_lock_error"] is None
    assert (scheduler["policy"], scheduler["priority"]) == (os.SCHED_FIFO, 42)
    restored = realtime.restore_priority(saved)
    assert restored["sched_restored"] and restored["memory_unlocked"]
    assert (scheduler["policy"], scheduler["priority"]) == (os.SCHED_BATCH, 0)
    assert libc.calls == [("mlockall", 3), ("munlockall",)]


def test_each_is_tried_independently(scheduler, monkeypatch):
    libc = FakeLibc(fail_with=errno.ENOMEM)  # e.g. ulimit -l too small
    monkeypatch.setattr(realtime, "_libc", lambda: libc)
    saved = realtime.raise_priority()
    assert saved["sched_fifo"] and not saved["memory_locked"]
    assert saved["memory_lock_error"] == "OSError: [Errno 12] Cannot allocate memory"
    restored = realtime.restore_priority(saved)
    assert restored["sched_restored"] and libc.calls == [("mlockall", 3)]  # no munlockall
    scheduler["refuse"] = True
    libc.fail_with = None
    saved = realtime.raise_priority()
    assert not saved["sched_fifo"] and saved["memory_locked"]


def test_a_bad_priority_and_a_failing_restore_never_raise(scheduler, monkeypatch):
    monkeypatch.setattr(realtime, "_libc", lambda: FakeLibc())

    def refuse(pid, policy, param):
        raise OSError(errno.EINVAL, "Invalid argument")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    saved = realtime.raise_priority(1000)
    assert saved["sched_fifo_error"] == "OSError: [Errno 22] Invalid argument"
    restored = realtime.restore_priority({"sched_fifo": True, "previous_policy": 0})
    assert not restored["sched_restored"]
    assert restored["sched_restore_error"].startswith("KeyError")


def test_the_real_calls_round_trip():
    """On this machine, unpatched: whatever the privilege, the policy ends as it began."""
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    saved = realtime.raise_priority()
    try:
        assert isinstance(saved["sched_fifo"], bool) and isinstance(saved["memory_locked"], bool)
        for ok, error in (
            ("sched_fifo", "sched_fifo_error"),
            ("memory_locked", "memory_lock_error"),
        ):
            assert (saved[error] is None) == saved[ok]
        if saved["sched_fifo"]:
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
    finally:
        restored = realtime.restore_priority(saved)
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    assert restored["sched_restored"] == saved["sched_fifo"]
    assert restored["memory_unlocked"] == saved["memory_locked"]
