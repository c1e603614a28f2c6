"""The CiA 402 power state machine, as both the driver and the emulated drives use it."""

from __future__ import annotations

import pytest

from hardware.canopen import cia402
from hardware.canopen.cia402 import State402, decode_statusword, next_state


@pytest.mark.parametrize("state", list(State402))
def test_statusword_round_trip(state: State402) -> None:
    sw = cia402.STATUSWORD_OF[state]
    # Manufacturer and "remote"/"target reached" bits must not change the decoded state.
    assert decode_statusword(sw) is state
    assert decode_statusword(sw | cia402.SW_REMOTE | cia402.SW_TARGET_REACHED | 0x4000) is state


def test_enable_sequence_and_quick_stop() -> None:
    s = State402.SWITCH_ON_DISABLED
    s = next_state(s, cia402.CW_SHUTDOWN, False)
    assert s is State402.READY_TO_SWITCH_ON
    s = next_state(s, cia402.CW_SWITCH_ON, False)
    assert s is State402.SWITCHED_ON
    s = next_state(s, cia402.CW_ENABLE_OPERATION, False)
    assert s is State402.OPERATION_ENABLED
    s = next_state(s, cia402.CW_QUICK_STOP, False)
    assert s is State402.QUICK_STOP_ACTIVE
    # Option code 6: re-enabling from quick stop is refused; only disable voltage leaves it.
    assert next_state(s, cia402.CW_ENABLE_OPERATION, False) is State402.QUICK_STOP_ACTIVE
    assert next_state(s, cia402.CW_DISABLE_VOLTAGE, False) is State402.SWITCH_ON_DISABLED


def test_fault_needs_a_rising_edge_of_fault_reset() -> None:
    s = State402.FAULT
    assert next_state(s, cia402.CW_ENABLE_OPERATION, False) is State402.FAULT
    assert next_state(s, cia402.CW_FAULT_RESET, False) is State402.FAULT
    assert next_state(s, cia402.CW_FAULT_RESET, True) is State402.SWITCH_ON_DISABLED


def test_enable_operation_is_not_reachable_by_skipping_states() -> None:
    assert (
        next_state(State402.SWITCH_ON_DISABLED, cia402.CW_ENABLE_OPERATION, False)
        is State402.READY_TO_SWITCH_ON
    )
