"""Object dictionary of a CiA 402 joint drive (Maxon EPOS4-class), built in code.

Both ends use it: the driver reads and writes these objects on the real drive, and the emulator
serves them. A clinic whose drives ship their own EDS passes that file instead
(``CanopenConfig.eds_path``); the driver only relies on the standard CiA 301/402 objects below.
"""

from __future__ import annotations

from canopen import objectdictionary as odmod
from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable
from canopen.sdo.base import SdoBase

# CiA 301 communication objects
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
COB_ID_SYNC = 0x1005
COMM_CYCLE_PERIOD = 0x1006
CONSUMER_HEARTBEAT = 0x1016
PRODUCER_HEARTBEAT = 0x1017
IDENTITY = 0x1018
# CiA 402 drive profile
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
TARGET_TORQUE = 0x6071
MAX_TORQUE = 0x6072
MOTOR_RATED_TORQUE = 0x6076
TORQUE_ACTUAL = 0x6077
TARGET_POSITION = 0x607A
ENCODER_RESOLUTION = 0x608F
GEAR_RATIO = 0x6091
SUPPORTED_MODES = 0x6502
# Manufacturer-specific: joint torque sensor (N·m at the joint, REAL32).
JOINT_TORQUE_SENSOR = 0x2100

DEVICE_TYPE_SERVO_402 = 0x00020192  # CiA 402, servo drive
MODE_CSP = 8
MODE_CSV = 9
MODE_CST = 10
SUPPORTED_MODES_CSP_CSV_CST = (1 << 7) | (1 << 8) | (1 << 9)
QUICK_STOP_OPTION_SLOW_DOWN_STAY = 6  # slow down on quick-stop ramp, stay in quick stop active


def _var(
    name: str,
    index: int,
    data_type: int,
    *,
    subindex: int = 0,
    access: str = "rw",
    default: int | None = None,
    pdo: bool = False,
) -> ODVariable:
    var = ODVariable(name, index, subindex)
    var.data_type = data_type
    var.access_type = access
    var.default = default
    var.pdo_mappable = pdo
    return var


def _record(name: str, index: int, members: list[ODVariable]) -> ODRecord:
    rec = ODRecord(name, index)
    for m in members:
        rec.add_member(m)
    return rec


def _pdo_comm(name: str, index: int, cob_id: int, relative: bool) -> ODRecord:
    sub0 = _var("Highest sub-index supported", index, odmod.UNSIGNED8, access="ro", default=5)
    cob = _var("COB-ID", index, odmod.UNSIGNED32, subindex=1, default=cob_id)
    cob.relative = relative
    return _record(
        name,
        index,
        [
            sub0,
            cob,
            _var("Transmission type", index, odmod.UNSIGNED8, subindex=2, default=1),
            _var("Inhibit time", index, odmod.UNSIGNED16, subindex=3, default=0),
            _var("Event timer", index, odmod.UNSIGNED16, subindex=5, default=0),
        ],
    )


def _pdo_map(name: str, index: int, defaults: list[int]) -> ODRecord:
    members = [_var("Number of mapped objects", index, odmod.UNSIGNED8, default=len(defaults))]
    for i in range(1, 9):
        default = defaults[i - 1] if i <= len(defaults) else 0
        members.append(
            _var(f"Mapped object {i}", index, odmod.UNSIGNED32, subindex=i, default=default)
        )
    return _record(name, index, members)


def build_drive_od(
    *,
    motor_rated_torque_mnm: int = 1000,
    encoder_increments_per_rev: int = 4096,
    gear_motor_revs: int = 1,
    gear_shaft_revs: int = 1,
    heartbeat_ms: int = 0,
) -> ObjectDictionary:
    """The drive's object dictionary with its factory defaults (PDOs disabled until mapped)."""
    od = ObjectDictionary()
    od.add_object(
        _var(
            "Device type", DEVICE_TYPE, odmod.UNSIGNED32, access="ro", default=DEVICE_TYPE_SERVO_402
        )
    )
    od.add_object(_var("Error register", ERROR_REGISTER, odmod.UNSIGNED8, access="ro", default=0))
    od.add_object(_var("COB-ID SYNC", COB_ID_SYNC, odmod.UNSIGNED32, default=0x80))
    od.add_object(
        _var("Communication cycle period", COMM_CYCLE_PERIOD, odmod.UNSIGNED32, default=0)
    )
    hb_cons = ODArray("Consumer heartbeat time", CONSUMER_HEARTBEAT)
    hb_cons.add_member(
        _var("Number of entries", CONSUMER_HEARTBEAT, odmod.UNSIGNED8, access="ro", default=1)
    )
    hb_cons.add_member(
        _var(
            "Consumer heartbeat time 1", CONSUMER_HEARTBEAT, odmod.UNSIGNED32, subindex=1, default=0
        )
    )
    od.add_object(hb_cons)
    od.add_object(
        _var("Producer heartbeat time", PRODUCER_HEARTBEAT, odmod.UNSIGNED16, default=heartbeat_ms)
    )
    od.add_object(
        _record(
            "Identity object",
            IDENTITY,
            [
                _var(
                    "Highest sub-index supported", IDENTITY, odmod.UNSIGNED8, access="ro", default=4
                ),
                _var(
                    "Vendor-ID", IDENTITY, odmod.UNSIGNED32, subindex=1, access="ro", default=0xFB
                ),
                _var(
                    "Product code",
                    IDENTITY,
                    odmod.UNSIGNED32,
                    subindex=2,
                    access="ro",
                    default=0x402,
                ),
                _var(
                    "Revision number",
                    IDENTITY,
                    odmod.UNSIGNED32,
                    subindex=3,
                    access="ro",
                    default=1,
                ),
                _var(
                    "Serial number", IDENTITY, odmod.UNSIGNED32, subindex=4, access="ro", default=0
                ),
            ],
        )
    )
    # Receive PDOs: controlword + target torque, target position (CSP available).
    od.add_object(_pdo_comm("RPDO1 communication", 0x1400, 0x80000200, True))
    od.add_object(_pdo_comm("RPDO2 communication", 0x1401, 0x80000300, True))
    od.add_object(_pdo_map("RPDO1 mapping", 0x1600, []))
    od.add_object(_pdo_map("RPDO2 mapping", 0x1601, []))
    # Transmit PDOs: statusword + torque actual, position + velocity actual, torque sensor.
    od.add_object(_pdo_comm("TPDO1 communication", 0x1800, 0x80000180, True))
    od.add_object(_pdo_comm("TPDO2 communication", 0x1801, 0x80000280, True))
    od.add_object(_pdo_comm("TPDO3 communication", 0x1802, 0x80000380, True))
    od.add_object(_pdo_map("TPDO1 mapping", 0x1A00, []))
    od.add_object(_pdo_map("TPDO2 mapping", 0x1A01, []))
    od.add_object(_pdo_map("TPDO3 mapping", 0x1A02, []))

    od.add_object(
        _var(
            "Joint torque sensor",
            JOINT_TORQUE_SENSOR,
            odmod.REAL32,
            access="ro",
            default=0,
            pdo=True,
        )
    )
    od.add_object(
        _var("Error code", ERROR_CODE, odmod.UNSIGNED16, access="ro", default=0, pdo=True)
    )
    od.add_object(_var("Controlword", CONTROLWORD, odmod.UNSIGNED16, default=0, pdo=True))
    od.add_object(
        _var("Statusword", STATUSWORD, odmod.UNSIGNED16, access="ro", default=0, pdo=True)
    )
    od.add_object(
        _var(
            "Quick stop option code",
            QUICK_STOP_OPTION,
            odmod.INTEGER16,
            default=QUICK_STOP_OPTION_SLOW_DOWN_STAY,
        )
    )
    od.add_object(
        _var("Modes of operation", MODES_OF_OPERATION, odmod.INTEGER8, default=0, pdo=True)
    )
    od.add_object(
        _var(
            "Modes of operation display",
            MODES_DISPLAY,
            odmod.INTEGER8,
            access="ro",
            default=0,
            pdo=True,
        )
    )
    od.add_object(
        _var(
            "Position actual value",
            POSITION_ACTUAL,
            odmod.INTEGER32,
            access="ro",
            default=0,
            pdo=True,
        )
    )
    od.add_object(
        _var(
            "Velocity actual value",
            VELOCITY_ACTUAL,
            odmod.INTEGER32,
            access="ro",
            default=0,
            pdo=True,
        )
    )
    od.add_object(_var("Target torque", TARGET_TORQUE, odmod.INTEGER16, default=0, pdo=True))
    od.add_object(_var("Max torque", MAX_TORQUE, odmod.UNSIGNED16, default=1000))
    od.add_object(
        _var(
            "Motor rated torque",
            MOTOR_RATED_TORQUE,
            odmod.UNSIGNED32,
            default=motor_rated_torque_mnm,
        )
    )
    od.add_object(
        _var(
            "Torque actual value", TORQUE_ACTUAL, odmod.INTEGER16, access="ro", default=0, pdo=True
        )
    )
    od.add_object(_var("Target position", TARGET_POSITION, odmod.INTEGER32, default=0, pdo=True))
    od.add_object(
        _record(
            "Position encoder resolution",
            ENCODER_RESOLUTION,
            [
                _var(
                    "Highest sub-index supported",
                    ENCODER_RESOLUTION,
                    odmod.UNSIGNED8,
                    access="ro",
                    default=2,
                ),
                _var(
                    "Encoder increments",
                    ENCODER_RESOLUTION,
                    odmod.UNSIGNED32,
                    subindex=1,
                    default=encoder_increments_per_rev,
                ),
                _var(
                    "Motor revolutions", ENCODER_RESOLUTION, odmod.UNSIGNED32, subindex=2, default=1
                ),
            ],
        )
    )
    od.add_object(
        _record(
            "Gear ratio",
            GEAR_RATIO,
            [
                _var(
                    "Highest sub-index supported",
                    GEAR_RATIO,
                    odmod.UNSIGNED8,
                    access="ro",
                    default=2,
                ),
                _var(
                    "Motor revolutions",
                    GEAR_RATIO,
                    odmod.UNSIGNED32,
                    subindex=1,
                    default=gear_motor_revs,
                ),
                _var(
                    "Shaft revolutions",
                    GEAR_RATIO,
                    odmod.UNSIGNED32,
                    subindex=2,
                    default=gear_shaft_revs,
                ),
            ],
        )
    )
    od.add_object(
        _var(
            "Supported drive modes",
            SUPPORTED_MODES,
            odmod.UNSIGNED32,
            access="ro",
            default=SUPPORTED_MODES_CSP_CSV_CST,
        )
    )
    return od


class TypedSdo:
    """Integer access to a node's objects over SDO (client or local server), typed for mypy."""

    def __init__(self, sdo: SdoBase, od: ObjectDictionary) -> None:
        self._sdo = sdo
        self._od = od

    def _var(self, index: int, subindex: int) -> ODVariable:
        var = self._od.get_variable(index, subindex)
        if var is None:
            raise KeyError(f"object 0x{index:04X}:{subindex} is not in the object dictionary")
        return var

    def get(self, index: int, subindex: int = 0) -> int:
        value = self._var(index, subindex).decode_raw(self._sdo.upload(index, subindex))
        if not isinstance(value, int):
            raise TypeError(f"object 0x{index:04X}:{subindex} is not an integer")
        return value

    def set(self, index: int, subindex: int, value: int) -> None:
        self._sdo.download(index, subindex, self._var(index, subindex).encode_raw(value))
