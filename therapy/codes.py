"""The therapy modes and the numeric codes the telemetry's ``mode`` column records them by
(a leaf module: everything that names a mode imports it from here)."""

from __future__ import annotations

#: The therapy modes, in the order of their telemetry codes.
MODES: tuple[str, ...] = ("passive", "active", "active-assist", "active-resist", "mirror")
#: Numeric codes of the telemetry ``mode`` column: the modes, then the safety states.
MODE_CODES: dict[str, int] = {m: i + 1 for i, m in enumerate(MODES)} | {
    "estop": 20,
    "stopping": 21,
}
MODE_NAMES: dict[int, str] = {v: k for k, v in MODE_CODES.items()}
