"""Real-time set-up of the loop thread: policy parsing, the fallback, and leaving it again."""

from __future__ import annotations

import gc
import os
import threading

import pytest

from therapy.realtime import QuietGC, enter_realtime, leave_realtime, realtime_policy


def test_policy_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EXO_REALTIME", "OFF")
    assert realtime_policy() == "off"
    monkeypatch.setenv("EXO_REALTIME", "fast")
    with pytest.raises(ValueError, match="auto, off or required"):
        realtime_policy()


def test_off_leaves_the_scheduler_alone() -> None:
    before = os.sched_getscheduler(0)
    status = enter_realtime(policy="off")
    assert status.policy == "normal"
    assert os.sched_getscheduler(0) == before


def test_auto_raises_only_the_calling_thread_and_leaves_it_again() -> None:
    seen: dict[str, object] = {}

    def loop_thread() -> None:
        status = enter_realtime(policy="auto")
        seen["status"] = status
        seen["inside"] = os.sched_getscheduler(0)
        leave_realtime()
        seen["after"] = os.sched_getscheduler(0)

    t = threading.Thread(target=loop_thread)
    t.start()
    t.join()
    status = seen["status"]
    assert status.policy in ("fifo", "nice", "normal")  # type: ignore[attr-defined]
    if status.policy == "fifo":  # type: ignore[attr-defined]
        assert seen["inside"] == os.SCHED_FIFO
    assert seen["after"] == os.SCHED_OTHER
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the main thread never changed


def test_required_raises_when_fifo_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_a: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "nice", lambda inc: inc)  # never renice the test process itself
    with pytest.raises(PermissionError, match="required"):
        enter_realtime(policy="required")
    fallback = enter_realtime(policy="auto")
    assert (fallback.policy, fallback.priority) == ("nice", -10)
    leave_realtime()


def test_quiet_gc_disables_collection_and_restores_it() -> None:
    assert gc.isenabled()
    with QuietGC() as quiet:
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
        quiet.collect_young()
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0
