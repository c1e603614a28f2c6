"""A small, honest stand-in for ``therapy.loop`` used to test the runner's machinery alone.

It tracks a sinusoidal reference with a first-order joint model, honours pause / resume / stop /
estop / parameter changes between ticks exactly like the contract asks, and emits every
telemetry column of docs/CONTRACTS.md. The runner is loaded with
``loop_factory="tests.backend.test_runner_support:make_loop"``. No tests in this module.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from therapy.device import TAXEL_NAMES

LEG = ("hip_flexion", "knee_flexion", "ankle_dorsiflexion")
JOINTS = tuple(f"{side}_{j}" for side in ("left", "right") for j in LEG)
PER_JOINT = (
    "q_rad",
    "qd_rad_s",
    "q_ref_rad",
    "qd_ref_rad_s",
    "tau_device_nm",
    "tau_patient_nm",
    "tau_interaction_nm",
)


def contract_columns(joints: tuple[str, ...] = JOINTS) -> tuple[str, ...]:
    cols = ["t_s", "tick", "lateness_s", "mode", "fault"]
    for prefix in PER_JOINT:
        cols += [f"{prefix}.{j}" for j in joints]
    for foot in ("left", "right"):
        cols += [f"plantar_n.{foot}.{t}" for t in TAXEL_NAMES]
    cols += ["grf_n.left", "grf_n.right"]
    cols += ["cop_m.left.x", "cop_m.left.y", "cop_m.right.x", "cop_m.right.y"]
    cols += ["harness_n", "guidance_pct"]
    return tuple(cols)


class _NullDevice:
    """Context manager standing in for a device; records that it was made safe."""

    def __init__(self) -> None:
        self.estopped = False

    def start(self) -> None:
        pass

    def estop(self) -> None:
        self.estopped = True

    def close(self) -> None:
        pass

    def __enter__(self) -> _NullDevice:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SineLoop:
    """Reference ``amplitude_rad · sin(2π t / period_s)``; joint follows with time constant."""

    def __init__(self, spec: Mapping[str, Any], device: _NullDevice) -> None:
        params = dict(spec.get("parameters") or {})
        self.device = device
        self.dt_s = 0.001
        self.duration_s = spec.get("duration_s")
        # through the API: the registered amplitude_scale (× 1 rad), since unknown keys are refused
        self.amplitude_rad = float(params.get("amplitude_rad", params.get("amplitude_scale", 0.5)))
        self.period_s = float(params.get("period_s", 1.0))
        self.columns = contract_columns()
        self.string_columns = ("mode", "fault")
        self.finished = False
        self.outcome = "completed"
        self.mode = str(spec.get("mode", "passive"))
        self.paused = False
        self._estopped = False
        self.tick = 0
        self.t_active_s = 0.0
        self.q = np.zeros(len(JOINTS))
        self._events: list[tuple[str, float | None, dict[str, Any]]] = []
        self._rng = np.random.default_rng(int(params.get("seed", 0)))
        if "fail_at_tick" in params:
            self._fail_at = int(params["fail_at_tick"])
        else:
            self._fail_at = -1

    def pause(self) -> None:
        self.paused = True
        self._events.append(("mode_change", self.tick * self.dt_s, {"mode": "paused"}))

    def resume(self) -> None:
        self.paused = False

    def stop(self) -> None:
        self.finished = True
        self.outcome = "stopped"

    def estop(self) -> None:
        self.device.estop()
        self._estopped = True
        self.outcome = "estopped"

    def set_parameters(self, parameters: Mapping[str, Any]) -> None:
        for key, value in parameters.items():
            if key not in ("amplitude_rad", "period_s"):
                raise ValueError(f"parameters.{key}: unknown parameter")
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"parameters.{key}: must be a positive number")
            if key == "amplitude_rad" and value > 1.5:
                raise ValueError("parameters.amplitude_rad: above the joint range (1.5 rad)")
        self.amplitude_rad = float(parameters.get("amplitude_rad", self.amplitude_rad))
        self.period_s = float(parameters.get("period_s", self.period_s))

    def label(self, column: str, value: Any) -> str:
        return str(value)

    def pop_events(self) -> list[tuple[str, float | None, dict[str, Any]]]:
        out, self._events = self._events, []
        return out

    def step(self, lateness_s: float = 0.0) -> dict[str, Any]:
        if self.tick == self._fail_at:
            raise RuntimeError("injected loop failure")
        t = self.tick * self.dt_s
        if not self.paused and not self._estopped:
            self.t_active_s += self.dt_s
        phase = 2 * math.pi * self.t_active_s / self.period_s
        ref = np.full(len(JOINTS), self.amplitude_rad * math.sin(phase))
        tau = np.zeros(len(JOINTS)) if self._estopped else 40.0 * (ref - self.q)
        self.q += self.dt_s / 0.05 * (ref - self.q) if not self._estopped else 0.0
        self.q += 1e-4 * self._rng.standard_normal(len(JOINTS))
        rec: dict[str, Any] = {
            "t_s": t,
            "tick": self.tick,
            "lateness_s": lateness_s,
            "mode": "estop" if self._estopped else ("paused" if self.paused else self.mode),
            "fault": "estop" if self._estopped else "",
        }
        for i, j in enumerate(JOINTS):
            rec[f"q_rad.{j}"] = self.q[i]
            rec[f"qd_rad_s.{j}"] = 0.0
            rec[f"q_ref_rad.{j}"] = ref[i]
            rec[f"qd_ref_rad_s.{j}"] = 0.0
            rec[f"tau_device_nm.{j}"] = tau[i]
            rec[f"tau_patient_nm.{j}"] = 0.0
            rec[f"tau_interaction_nm.{j}"] = -tau[i]
        stance = 0.5 + 0.5 * math.sin(phase)
        for side, w in (("left", stance), ("right", 1.0 - stance)):
            for taxel in TAXEL_NAMES:
                rec[f"plantar_n.{side}.{taxel}"] = 100.0 * w
            rec[f"grf_n.{side}"] = 600.0 * w
            rec[f"cop_m.{side}.x"] = 0.1 * w
            rec[f"cop_m.{side}.y"] = 0.0
        rec["harness_n"] = 0.0
        rec["guidance_pct"] = 100.0
        self.tick += 1
        if self._estopped:
            # Record 50 ms of the device at rest after the e-stop, then end.
            self._after_estop = getattr(self, "_after_estop", 0) + 1
            if self._after_estop >= 50:
                self.finished = True
        if self.duration_s is not None and t + self.dt_s >= float(self.duration_s):
            self.finished = True
        return rec


def make_loop(spec: Mapping[str, Any], backend: str) -> tuple[SineLoop, _NullDevice]:
    device = _NullDevice()
    return SineLoop(spec, device), device


#: ``"<tick>:<seconds>[,<tick>:<seconds>...]"``: ticks at which :func:`make_stalling_loop`'s
#: product loop sleeps inside its step (the worker inherits the environment).
STALL_ENV = "EXO_TEST_STALLS"


def make_stalling_loop(spec: Mapping[str, Any], backend: str) -> tuple[Any, Any]:
    """The product loop (simulator + therapy.loop) whose step stalls at chosen ticks, as a
    loop blocked by the host would: for the watchdog tests."""
    import os
    import time

    from backend.services.runner import therapy_loop_factory

    loop, device = therapy_loop_factory(spec, backend)
    stalls = {
        int(tick): float(seconds)
        for tick, _, seconds in (
            item.partition(":") for item in os.environ.get(STALL_ENV, "").split(",") if item
        )
    }
    step = loop.step
    count = [0]

    def stalling_step(lateness_s: float) -> Any:
        row = step(lateness_s)
        pause = stalls.get(count[0])
        count[0] += 1
        if pause:
            time.sleep(pause)
        return row

    loop.step = stalling_step  # type: ignore[method-assign]
    return loop, device
