"""The CiA 402 power state machine: statusword decoding and the drive-side transitions."""

from __future__ import annotations

from enum import Enum


class State402(Enum):
    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# (mask, value) pairs of the statusword, CiA 402 table 30.
_SW_PATTERNS: tuple[tuple[int, int, State402], ...] = (
    (0x4F, 0x00, State402.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State402.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State402.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State402.SWITCHED_ON),
    (0x6F, 0x27, State402.OPERATION_ENABLED),
    (0x6F, 0x07, State402.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State402.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State402.FAULT),
)

STATUSWORD_OF: dict[State402, int] = {
    State402.NOT_READY_TO_SWITCH_ON: 0x0000,
    State402.SWITCH_ON_DISABLED: 0x0040,
    State402.READY_TO_SWITCH_ON: 0x0021,
    State402.SWITCHED_ON: 0x0023,
    State402.OPERATION_ENABLED: 0x0027,
    State402.QUICK_STOP_ACTIVE: 0x0007,
    State402.FAULT_REACTION_ACTIVE: 0x000F,
    State402.FAULT: 0x0008,
}

# Controlword commands (CiA 402 table 28), low byte.
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_FAULT_RESET = 0x0080
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10


def decode_statusword(statusword: int) -> State402:
    for mask, value, state in _SW_PATTERNS:
        if statusword & mask == value:
            return state
    return State402.NOT_READY_TO_SWITCH_ON


def next_state(state: State402, controlword: int, fault_reset_edge: bool) -> State402:
    """The drive's transition on a controlword (device control, CiA 402 §6.3)."""
    if state is State402.FAULT:
        return State402.SWITCH_ON_DISABLED if fault_reset_edge else state
    if state in (State402.FAULT_REACTION_ACTIVE, State402.NOT_READY_TO_SWITCH_ON):
        return state
    enable_voltage = bool(controlword & 0x02)
    quick_stop_off = bool(controlword & 0x04)  # bit 2 low = quick stop requested
    switch_on = bool(controlword & 0x01)
    enable_op = bool(controlword & 0x08)
    if not enable_voltage:
        return State402.SWITCH_ON_DISABLED
    if state is State402.QUICK_STOP_ACTIVE:
        # Option code 6: stay in quick stop until voltage is disabled.
        return state
    if not quick_stop_off:
        if state is State402.OPERATION_ENABLED:
            return State402.QUICK_STOP_ACTIVE
        return State402.SWITCH_ON_DISABLED
    if state is State402.SWITCH_ON_DISABLED:
        return State402.READY_TO_SWITCH_ON
    if state is State402.READY_TO_SWITCH_ON:
        return State402.SWITCHED_ON if switch_on else state
    if state is State402.SWITCHED_ON:
        if not switch_on:
            return State402.READY_TO_SWITCH_ON
        return State402.OPERATION_ENABLED if enable_op else state
    if state is State402.OPERATION_ENABLED:
        if not switch_on:
            return State402.READY_TO_SWITCH_ON
        return state if enable_op else State402.SWITCHED_ON
    return state
