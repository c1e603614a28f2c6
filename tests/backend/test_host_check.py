"""``exo host-check``: the clinic IT's test of whether a machine can run 1 kHz sessions.

The verdict on figures made by hand, the command on this machine (its invariants, whatever
the machine), and a paused machine made for real: the command's process group (the pacing
loop and its host witness) stopped with SIGSTOP for 80 ms, as a hypervisor freezes a VM."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from backend.services.host_witness import WATCHDOG_LIMIT_S, _fifo_allowed, verdict

ROOT = Path(__file__).resolve().parents[2]
EXO = [sys.executable, "-c", "from backend.cli import app; app()"]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("EXO_")}
    env["PYTHONPATH"] = str(ROOT)
    return env


def test_the_watchdog_limit_is_the_supervisors() -> None:
    from therapy.safety import SafetyConfig

    assert SafetyConfig.max_lateness_s == WATCHDOG_LIMIT_S


def test_the_verdict_names_each_reason() -> None:
    calm = np.full(5000, 0.00005)
    ok = verdict(calm, calm, [], 5.0)
    assert ok["fit"] and ok["reasons"] == [] and ok["stalls_over_watchdog"] == 0
    assert ok["lateness_p99_ms"] == pytest.approx(0.05)
    stalled = calm.copy()
    stalled[3000] = 0.025  # one 25 ms stall: the watchdog would have stopped a session
    bad = verdict(stalled, stalled, [0.024], 5.0)
    assert not bad["fit"] and bad["stalls_over_watchdog"] == 1
    assert any("watchdog" in r and "25.0 ms" in r for r in bad["reasons"])
    assert any("machine itself paused 1 time" in r for r in bad["reasons"])
    assert bad["host_pauses_over_watchdog_ms"] == [24.0]
    # a slow host without stalls: 2 % of ticks 3 ms late
    slow = calm.copy()
    slow[::50] = 0.003
    s = verdict(slow, calm, None, 5.0)
    assert (
        not s["fit"]
        and s["stalls_over_watchdog"] == 0
        and s["host_pauses_over_watchdog_ms"] is None
    )
    assert [r for r in s["reasons"] if "p99" in r]
    # a stall exactly at the limit is not past it (the supervisor's test is strict)
    edge = calm.copy()
    edge[10] = WATCHDOG_LIMIT_S
    assert verdict(edge, edge, [], 5.0)["stalls_over_watchdog"] == 0


def test_the_command_measures_this_machine() -> None:
    r = subprocess.run(
        [*EXO, "host-check", "--seconds", "1", "--json"],
        env=_env(), cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode in (0, 1), r.stderr
    out = json.loads(r.stdout)
    assert out["ticks"] == 1000
    assert 0.0 <= out["lateness_p50_ms"] <= out["lateness_p99_ms"] <= out["lateness_max_ms"]
    assert out["fit"] == (r.returncode == 0) == (out["reasons"] == [])
    assert out["host_witness"] == _fifo_allowed()


def test_bad_input_is_one_line_and_exit_2() -> None:
    r = subprocess.run(
        [*EXO, "host-check", "--seconds", "0"],
        env=_env(), cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "--seconds" in lines[0], r.stderr


@pytest.mark.skipif(not _fifo_allowed(), reason="the host witness needs SCHED_FIFO")
def test_a_paused_machine_is_not_fit_and_the_witness_says_it_paused() -> None:
    proc = subprocess.Popen(
        [*EXO, "host-check", "--seconds", "6", "--json"],
        env=_env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    try:
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
        deadline = time.monotonic() + 60
        while not children.read_text().split():  # the witness process is being started
            assert time.monotonic() < deadline, "the host witness never started"
            time.sleep(0.02)
        time.sleep(2.5)  # its first beat, then well into the 6 s measurement
        os.killpg(proc.pid, signal.SIGSTOP)
        time.sleep(0.08)
        os.killpg(proc.pid, signal.SIGCONT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, (stdout, stderr)
    out = json.loads(stdout)
    assert out["stalls_over_watchdog"] >= 1 and out["lateness_max_ms"] >= 60.0
    assert out["host_pauses_over_watchdog_ms"] and max(out["host_pauses_over_watchdog_ms"]) >= 60.0
    assert any("machine itself paused" in r for r in out["reasons"])
