"""CANopen (CiA 301/402) joint drives behind the ExoDevice protocol, and their emulator."""

from hardware.canopen.cia402 import State402, decode_statusword
from hardware.canopen.driver import CanopenConfig, CanopenExo, DriveConfigError
from hardware.canopen.emulator import DriveEmulator, DriveSpec

__all__ = [
    "CanopenConfig",
    "CanopenExo",
    "DriveConfigError",
    "DriveEmulator",
    "DriveSpec",
    "State402",
    "decode_statusword",
]
