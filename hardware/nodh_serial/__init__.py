"""Paper 003's NOD-H microcontroller over a serial line: protocol, driver, emulated board, and
the session factory (``build_exo``: the real board from ``EXO_NODH_*``, or the emulated stack)."""

from hardware.nodh_serial.board import EmulatedBoard
from hardware.nodh_serial.driver import NodhSerialExo
from hardware.nodh_serial.emulated import EmulatedNodhExo
from hardware.nodh_serial.factory import NodhSettings, build_exo
from hardware.nodh_serial.protocol import DcMotor, ProtocolError, StatusLine

__all__ = [
    "DcMotor",
    "EmulatedBoard",
    "EmulatedNodhExo",
    "NodhSerialExo",
    "NodhSettings",
    "ProtocolError",
    "StatusLine",
    "build_exo",
]
