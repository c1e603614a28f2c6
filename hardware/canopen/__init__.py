"""CANopen (CiA 301/402) joint drives behind the ExoDevice protocol, and their emulator."""

from hardware.canopen.cia402 import State402, decode_statusword
from hardware.canopen.driver import CanopenConfig, CanopenExo, DriveConfigError
from hardware.canopen.emulated import EmulatedCanopenExo
from hardware.canopen.emulator import DriveEmulator, DriveSpec
from hardware.canopen.factory import CanSettings, build_exo

__all__ = [
    "CanSettings",
    "CanopenConfig",
    "CanopenExo",
    "DriveConfigError",
    "DriveEmulator",
    "DriveSpec",
    "EmulatedCanopenExo",
    "State402",
    "build_exo",
    "decode_statusword",
]
