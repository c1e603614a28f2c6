"""Paper 003's NOD-H microcontroller over a serial line: protocol, driver, emulated board."""

from hardware.nodh_serial.board import EmulatedBoard
from hardware.nodh_serial.driver import NodhSerialExo
from hardware.nodh_serial.protocol import DcMotor, ProtocolError, StatusLine

__all__ = ["DcMotor", "EmulatedBoard", "NodhSerialExo", "ProtocolError", "StatusLine"]
