"""Emulated CiA 402 joint drives on a CAN bus, whose motors are an ExoDevice's joints.

Each actuated joint of the wrapped device (normally ``sim.SimulatedExo``) becomes one canopen
``LocalNode`` serving the object dictionary of ``od.py``. On every SYNC the emulator applies the
drives' target torques to the device, steps it one control period, and answers with the
transmit PDOs, as real drives do in cyclic synchronous torque mode. Faults can be injected:
a drive that stops its heartbeat, an EMCY, NaN from the torque sensor, wrong start-up units.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import can
import canopen
import numpy as np

from hardware.canopen import cia402
from hardware.canopen import od as odx
from hardware.canopen.cia402 import State402
from therapy.device import ExoDevice

EMCY_OVER_CURRENT = 0x2310
EMCY_FOLLOWING_ERROR = 0x8611
EMCY_HEARTBEAT = 0x8130


class FaultInjectingBus(can.BusABC):
    """A CAN controller on a virtual bus that can be sent bus-off (no transmit, no receive)."""

    def __init__(self, channel: str, **kwargs: Any) -> None:
        self._inner = can.Bus(interface="virtual", channel=channel, **kwargs)
        self.bus_off = False
        self.channel_info = f"fault-injecting {self._inner.channel_info}"
        super().__init__(channel=channel)

    def go_bus_off(self) -> None:
        self.bus_off = True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.bus_off:
            raise can.CanOperationError("CAN controller is bus-off")
        self._inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._inner.recv(timeout)
        if self.bus_off:
            return None, False
        return msg, False

    def shutdown(self) -> None:
        if not self._is_shutdown:
            self._inner.shutdown()
        super().shutdown()


@dataclass
class DriveSpec:
    """One joint drive: the joint it turns and its units."""

    joint: str
    node_id: int
    gear_ratio: float
    motor_rated_torque_nm: float  # motor side
    peak_torque_nm: float  # joint side
    encoder_increments_per_rev: int = 4096
    max_speed_rad_s: float = 10.0

    @property
    def rad_per_increment(self) -> float:
        return 2.0 * math.pi / (self.encoder_increments_per_rev * self.gear_ratio)

    @property
    def joint_nm_per_permille(self) -> float:
        return self.motor_rated_torque_nm * self.gear_ratio / 1000.0


def gear_fraction(gear_ratio: float) -> tuple[int, int]:
    """Gear ratio as the integers (motor revolutions, shaft revolutions) of object 0x6091."""
    from fractions import Fraction

    frac = Fraction(gear_ratio).limit_denominator(1000)
    return frac.numerator, frac.denominator


@dataclass
class _Drive:
    spec: DriveSpec
    node: canopen.LocalNode
    sdo: odx.TypedSdo
    state: State402 = State402.SWITCH_ON_DISABLED
    last_controlword: int = 0
    target_torque_permille: int = 0
    hold_q_rad: float | None = None
    heartbeat_stopped: bool = False
    heartbeat_period_s: float = 0.0
    heartbeat_sent_s: float = 0.0
    nan_sensor: bool = False
    master_timeout_ms: int = 0
    applied_torque_nm: float = 0.0
    max_torque_permille: int = 1000
    rpdo_struct: struct.Struct | None = None
    rpdo_fields: tuple[int, ...] = ()
    tpdo_layout: list[tuple[int, struct.Struct, tuple[int, ...]]] = field(default_factory=list)


_TYPE_FMT = {
    0x6040: "H",
    0x6071: "h",
    0x607A: "l",
    0x6060: "b",
    0x6041: "H",
    0x6061: "b",
    0x6064: "l",
    0x606C: "l",
    0x6077: "h",
    0x603F: "H",
    0x2100: "f",
}


class DriveEmulator:
    """CiA 402 drives for every actuated joint of ``device``, on ``channel``."""

    def __init__(
        self,
        device: ExoDevice,
        specs: list[DriveSpec],
        *,
        channel: str,
        interface: str = "virtual",
        master_node_id: int = 0x7F,
        report_gear: dict[int, float] | None = None,
        report_encoder: dict[int, int] | None = None,
        supported_modes: dict[int, int] | None = None,
    ) -> None:
        if len(specs) != len(device.actuated_joint_names):
            raise ValueError(
                f"{len(specs)} drive specs for {len(device.actuated_joint_names)} actuated joints"
            )
        self.device = device
        self.specs = specs
        self.master_node_id = master_node_id
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.05  # short receive timeout: quick, clean shutdown
        self.network.connect(interface=interface, channel=channel, receive_own_messages=False)
        self._lock = threading.Lock()
        self._last_master_hb = time.monotonic()
        self.sync_count = 0
        self.drives: list[_Drive] = []
        for spec in specs:
            gear = (report_gear or {}).get(spec.node_id, spec.gear_ratio)
            g_motor, g_shaft = gear_fraction(gear)
            od = odx.build_drive_od(
                motor_rated_torque_mnm=round(spec.motor_rated_torque_nm * 1000),
                encoder_increments_per_rev=(report_encoder or {}).get(
                    spec.node_id, spec.encoder_increments_per_rev
                ),
                gear_motor_revs=g_motor,
                gear_shaft_revs=g_shaft,
            )
            if supported_modes and spec.node_id in supported_modes:
                modes_var = od.get_variable(odx.SUPPORTED_MODES)
                assert modes_var is not None
                modes_var.default = supported_modes[spec.node_id]
            node = canopen.LocalNode(spec.node_id, od)
            self.network.add_node(node)
            drive = _Drive(spec=spec, node=node, sdo=odx.TypedSdo(node.sdo, od))
            node.add_write_callback(self._make_write_cb(drive))
            node.add_read_callback(self._make_read_cb(drive))
            self.drives.append(drive)
        self._joint_index = [list(device.joint_names).index(s.joint) for s in specs]
        self._state = device.read()
        self.network.subscribe(0x80, self._on_sync)
        self.network.subscribe(0, self._on_nmt)
        self.network.subscribe(0x700 + master_node_id, self._on_master_heartbeat)
        self._watch_stop = threading.Event()
        self._watch = threading.Thread(target=self._watch_master, name="drive-watch", daemon=True)

    # -- life cycle -------------------------------------------------------------------------
    def start(self) -> None:
        self.device.start()
        self._state = self.device.read()
        for d in self.drives:
            d.node.nmt.send_command(0x81)  # reset: boot-up message
            d.node.nmt.send_command(0x80)  # pre-operational
            d.node.nmt.stop_heartbeat()  # produced by _send_heartbeats, not a thread per node
            d.heartbeat_period_s = d.sdo.get(odx.PRODUCER_HEARTBEAT) / 1000.0
        self._watch.start()

    def close(self) -> None:
        self._watch_stop.set()
        for d in self.drives:
            d.node.nmt.stop_heartbeat()
        self.network.disconnect()

    # -- fault injection ---------------------------------------------------------------------
    def stop_heartbeat(self, node_id: int) -> None:
        """The drive goes silent (cable cut): no heartbeat, no PDOs, motor off."""
        d = self._drive(node_id)
        d.heartbeat_stopped = True
        d.node.nmt.stop_heartbeat()

    def send_emcy(self, node_id: int, code: int) -> None:
        """The drive detects ``code`` (e.g. over-current): fault state, motor off, EMCY sent."""
        d = self._drive(node_id)
        with self._lock:
            d.state = State402.FAULT
        d.node.data_store.setdefault(odx.ERROR_CODE, {})[0] = struct.pack("<H", code)
        d.node.emcy.send(code, register=0x01)

    def inject_nan(self, node_id: int) -> None:
        self._drive(node_id).nan_sensor = True

    def drive_state(self, node_id: int) -> State402:
        return self._drive(node_id).state

    def _drive(self, node_id: int) -> _Drive:
        for d in self.drives:
            if d.spec.node_id == node_id:
                return d
        raise KeyError(f"no drive with node id {node_id}")

    # -- CANopen services --------------------------------------------------------------------
    def _make_write_cb(self, drive: _Drive):
        def on_write(index: int, subindex: int, od: object, data: bytes) -> None:
            if index == odx.CONTROLWORD:
                (cw,) = struct.unpack("<H", data)
                self._apply_controlword(drive, cw)
            elif index == odx.MODES_OF_OPERATION:
                drive.node.data_store.setdefault(odx.MODES_DISPLAY, {})[0] = bytes(data)
            elif index == odx.PRODUCER_HEARTBEAT:
                # canopen's NmtSlave starts a timer thread per node on this write; one producer
                # for all emulated drives (SYNC handler + watch thread) keeps a loaded host from
                # starving six timer threads of the GIL.
                drive.node.nmt.stop_heartbeat()
                (period_ms,) = struct.unpack("<H", data)
                drive.heartbeat_period_s = period_ms / 1000.0
            elif index == odx.CONSUMER_HEARTBEAT and subindex == 1:
                (value,) = struct.unpack("<L", data)
                drive.master_timeout_ms = value & 0xFFFF
                self._last_master_hb = time.monotonic()

        return on_write

    def _make_read_cb(self, drive: _Drive):
        def on_read(index: int, subindex: int, od: object) -> int | None:
            if index == odx.STATUSWORD:
                return cia402.STATUSWORD_OF[drive.state] | cia402.SW_REMOTE
            return None

        return on_read

    def _apply_controlword(self, drive: _Drive, cw: int) -> None:
        with self._lock:
            edge = bool(cw & cia402.CW_FAULT_RESET) and not (
                drive.last_controlword & cia402.CW_FAULT_RESET
            )
            before = drive.state
            drive.state = cia402.next_state(drive.state, cw, edge)
            drive.last_controlword = cw
            if (
                drive.state is State402.QUICK_STOP_ACTIVE
                and before is not State402.QUICK_STOP_ACTIVE
            ):
                drive.hold_q_rad = None  # captured on the next SYNC
            if before is State402.FAULT and drive.state is not State402.FAULT:
                drive.node.data_store.setdefault(odx.ERROR_CODE, {})[0] = b"\x00\x00"

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        cmd, node_id = data[0], data[1]
        if cmd == 0x01:  # start: the PDO configuration written by SDO takes effect
            for d in self.drives:
                if node_id in (0, d.spec.node_id):
                    self._load_pdo_layout(d)

    def _load_pdo_layout(self, d: _Drive) -> None:
        d.max_torque_permille = int(d.sdo.get(odx.MAX_TORQUE))

        def mapping(map_index: int) -> tuple[int, ...]:
            count = d.sdo.get(map_index, 0)
            return tuple(d.sdo.get(map_index, i) >> 16 for i in range(1, count + 1))

        rpdo_cob = d.sdo.get(0x1400, 1)
        rpdo_fields = mapping(0x1600)
        if not rpdo_cob & 0x80000000 and rpdo_fields:
            d.rpdo_fields = rpdo_fields
            d.rpdo_struct = struct.Struct("<" + "".join(_TYPE_FMT[i] for i in rpdo_fields))
            self.network.subscribe(rpdo_cob & 0x7FF, self._make_rpdo_cb(d))
        d.tpdo_layout = []
        for n in range(3):
            cob = d.sdo.get(0x1800 + n, 1)
            fields = mapping(0x1A00 + n)
            if cob & 0x80000000 or not fields:
                continue
            fmt = struct.Struct("<" + "".join(_TYPE_FMT[i] for i in fields))
            d.tpdo_layout.append((cob & 0x7FF, fmt, fields))

    def _make_rpdo_cb(self, d: _Drive):
        def on_rpdo(can_id: int, data: bytearray, timestamp: float) -> None:
            if d.heartbeat_stopped or d.rpdo_struct is None:
                return
            values = d.rpdo_struct.unpack(bytes(data))
            for index, value in zip(d.rpdo_fields, values, strict=True):
                if index == odx.CONTROLWORD and value != d.last_controlword:
                    self._apply_controlword(d, int(value))
                elif index == odx.TARGET_TORQUE:
                    d.target_torque_permille = int(value)

        return on_rpdo

    def _on_master_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._last_master_hb = time.monotonic()

    def _send_heartbeats(self) -> None:
        now = time.monotonic()
        for d in self.drives:
            if d.heartbeat_stopped or d.heartbeat_period_s <= 0:
                continue
            if now - d.heartbeat_sent_s >= d.heartbeat_period_s:
                d.heartbeat_sent_s = now
                self.network.send_message(0x700 + d.spec.node_id, bytes([d.node.nmt._state]))

    def _watch_master(self) -> None:
        # A drive whose consumer-heartbeat time elapses faults and switches its motor off.
        while not self._watch_stop.wait(0.002):
            self._send_heartbeats()
            silent_ms = (time.monotonic() - self._last_master_hb) * 1000.0
            for d in self.drives:
                if (
                    d.master_timeout_ms
                    and silent_ms > d.master_timeout_ms
                    and d.state
                    not in (
                        State402.FAULT,
                        State402.SWITCH_ON_DISABLED,
                    )
                ):
                    self.send_emcy(d.spec.node_id, EMCY_HEARTBEAT)

    # -- the cycle ---------------------------------------------------------------------------
    def _drive_torque_nm(self, d: _Drive, q_rad: float, qd_rad_s: float) -> float:
        peak = d.spec.peak_torque_nm
        if d.state is State402.OPERATION_ENABLED and not d.heartbeat_stopped:
            limit = min(peak, d.max_torque_permille * d.spec.joint_nm_per_permille)
            tau = d.target_torque_permille * d.spec.joint_nm_per_permille
            return float(np.clip(tau, -limit, limit))
        if d.state is State402.QUICK_STOP_ACTIVE and not d.heartbeat_stopped:
            # Quick stop, option 6: decelerate and hold where the joint came to rest.
            if d.hold_q_rad is None:
                d.hold_q_rad = q_rad
            kp = peak / 0.05
            kd = 2.0 * math.sqrt(kp * 0.5)
            return float(np.clip(kp * (d.hold_q_rad - q_rad) - kd * qd_rad_s, -peak, peak))
        return 0.0

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.sync_count += 1
        self._send_heartbeats()
        state = self._state  # only this handler steps the device: last SYNC's reading holds
        torques = np.zeros(len(self.drives))
        with self._lock:
            for k, d in enumerate(self.drives):
                i = self._joint_index[k]
                torques[k] = self._drive_torque_nm(
                    d, float(state.q_rad[i]), float(state.qd_rad_s[i])
                )
                d.applied_torque_nm = float(torques[k])
        self.device.command(torques)
        self.device.advance()
        state = self._state = self.device.read()
        for k, d in enumerate(self.drives):
            if d.heartbeat_stopped or not d.tpdo_layout:
                continue
            i = self._joint_index[k]
            q = float(state.q_rad[i])
            qd = float(state.qd_rad_s[i])
            sensor = float("nan") if d.nan_sensor else float(state.tau_nm[i])
            values = {
                odx.STATUSWORD: cia402.STATUSWORD_OF[d.state] | cia402.SW_REMOTE,
                odx.MODES_DISPLAY: odx.MODE_CST,
                odx.POSITION_ACTUAL: round(q / d.spec.rad_per_increment),
                odx.VELOCITY_ACTUAL: round(qd / d.spec.rad_per_increment),
                odx.TORQUE_ACTUAL: round(d.applied_torque_nm / d.spec.joint_nm_per_permille),
                odx.ERROR_CODE: 0,
                odx.JOINT_TORQUE_SENSOR: sensor,
            }
            for cob, fmt, fields in d.tpdo_layout:
                self.network.send_message(cob, fmt.pack(*(values[f] for f in fields)))
