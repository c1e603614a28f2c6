"""``ExoDevice`` over CANopen: one CiA 402 drive (Maxon EPOS4-class) per actuated joint.

Start-up: NMT reset → pre-operational, SDO configuration checked against the device profile
(cyclic synchronous torque mode, encoder resolution and gear ratio → SI units, torque limit),
PDO mapping, heartbeat producer/consumer, NMT start, CiA 402 enable. Each control period:
target torques and controlwords by RPDO, one SYNC, then the drives' TPDOs (statusword, torque,
position, velocity, joint torque sensor). Any lost heartbeat, EMCY, missing PDO, bus error or
non-finite value safe-stops every joint (quick stop, 0x605A option 6) and latches a fault: no
torque is sent again until ``reset()``.
"""

from __future__ import annotations

import contextlib
import math
import struct
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import can
import canopen
import numpy as np

from hardware.canopen import cia402
from hardware.canopen import od as odx
from hardware.canopen.cia402 import State402
from hardware.canopen.emulator import DriveSpec, gear_fraction
from therapy.device import DeviceState, FaultEvent, FloatArray, SafeContext

EMCY_NAMES = {
    0x2310: "over_current",
    0x3210: "over_voltage",
    0x4310: "over_temperature",
    0x8611: "following_error",
    0x8130: "heartbeat_lost",
    0x8120: "can_passive",
    0x8140: "bus_off",
}


class DriveConfigError(RuntimeError):
    """A drive's start-up configuration does not match the device profile: refuse to start."""


@dataclass(frozen=True)
class CanopenConfig:
    channel: str = "can0"
    interface: str = "socketcan"
    bitrate: int = 1_000_000
    master_node_id: int = 0x7F
    heartbeat_ms: int = 50  # drive heartbeat producer period we configure
    heartbeat_timeout_factor: float = 1.5  # consumer timeout = factor × period (< 2 periods)
    master_heartbeat_ms: int = 50
    pdo_timeout_s: float = 0.010  # wait for a cycle's TPDOs at most this long
    missed_cycles_fault: int = 5
    sdo_timeout_s: float = 0.5
    eds_path: str | None = None


_RPDO1 = ((odx.CONTROLWORD, 16), (odx.TARGET_TORQUE, 16))
_TPDO1 = ((odx.STATUSWORD, 16), (odx.TORQUE_ACTUAL, 16), (odx.JOINT_TORQUE_SENSOR, 32))
_TPDO2 = ((odx.POSITION_ACTUAL, 32), (odx.VELOCITY_ACTUAL, 32))
_RPDO1_STRUCT = struct.Struct("<Hh")
_TPDO1_STRUCT = struct.Struct("<Hhf")
_TPDO2_STRUCT = struct.Struct("<ll")


class _Node:
    def __init__(self, spec: DriveSpec, remote: canopen.RemoteNode) -> None:
        self.spec = spec
        self.remote = remote
        self.sdo = odx.TypedSdo(remote.sdo, remote.object_dictionary)
        self.statusword = 0
        self.torque_permille = 0
        self.sensor_nm = 0.0
        self.position_inc = 0
        self.velocity_inc_s = 0
        self.got_tpdo1 = False
        self.got_tpdo2 = False
        self.last_heartbeat_s = time.monotonic()
        self.missed_cycles = 0


class CanopenExo(SafeContext):
    """The exoskeleton's drives on a CAN bus (one node per actuated joint)."""

    def __init__(
        self,
        specs: Sequence[DriveSpec],
        *,
        config: CanopenConfig | None = None,
        dt_s: float = 0.001,
        bus: can.BusABC | None = None,
    ) -> None:
        if not specs:
            raise ValueError("a CANopen exoskeleton needs at least one drive")
        self.config = config or CanopenConfig()
        self._dt_s = dt_s
        self.specs = list(specs)
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = 0.05  # short receive timeout: quick, clean shutdown
        self._nodes: list[_Node] = []
        self._cycle = threading.Condition()
        self._pending = 0
        self._started = False
        self._latched: FaultEvent | None = None
        self._new_faults: list[FaultEvent] = []
        self.fault_log: list[FaultEvent] = []
        self._t0 = time.monotonic()
        self._t_s = 0.0
        self._cycles = 0
        self._target_permille = np.zeros(len(self.specs), dtype=np.int64)
        self._controlword = cia402.CW_ENABLE_OPERATION
        self._hb_sent_s = 0.0
        self._max_permille = np.zeros(len(self.specs))
        n = len(self.specs)
        self._q = np.zeros(n)
        self._qd = np.zeros(n)
        self._tau = np.zeros(n)
        self.sync_sent_s: list[float] = []

    # -- ExoDevice ----------------------------------------------------------------------------
    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(s.joint for s in self.specs)

    @property
    def actuated_joint_names(self) -> tuple[str, ...]:
        return self.joint_names

    @property
    def dt_s(self) -> float:
        return self._dt_s

    @property
    def faulted(self) -> FaultEvent | None:
        return self._latched

    def start(self) -> None:
        cfg = self.config
        # With a bus given, connect() only starts the notifier on it.
        self.network.connect(interface=cfg.interface, channel=cfg.channel, bitrate=cfg.bitrate)
        for spec in self.specs:
            od = cfg.eds_path or odx.build_drive_od()
            remote = canopen.RemoteNode(spec.node_id, od)
            remote.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout_s
            self.network.add_node(remote)
            node = _Node(spec, remote)
            self._nodes.append(node)
            remote.nmt.add_heartbeat_callback(self._make_hb_cb(node))
            remote.emcy.add_callback(self._make_emcy_cb(node))
        try:
            for node in self._nodes:
                self._configure(node)
            self._send_heartbeat(force=True)
            for node in self._nodes:
                self._subscribe_pdos(node)
            self.network.send_message(0, bytes([0x01, 0]))  # NMT start all
            for node in self._nodes:
                self._enable(node)
                self._send_heartbeat(force=True)
        except canopen.SdoCommunicationError as exc:
            self.close()
            raise DriveConfigError(f"no SDO answer during start-up: {exc}") from exc
        except DriveConfigError:
            self.close()
            raise
        self._started = True
        self._t0 = time.monotonic()
        now = time.monotonic()
        for node in self._nodes:
            node.last_heartbeat_s = now
        self.advance()

    def _send_heartbeat(self, *, force: bool = False) -> None:
        # Produced from the control loop itself, not a timer thread: if the loop stalls, the
        # heartbeat stops and every drive's consumer timeout stops its motor.
        now = time.monotonic()
        if force or now - self._hb_sent_s >= self.config.master_heartbeat_ms / 1000.0:
            self._hb_sent_s = now
            self.network.send_message(0x700 + self.config.master_node_id, bytes([0x05]))

    def _configure(self, node: _Node) -> None:
        spec, sdo = node.spec, node.sdo
        joint = spec.joint
        node.remote.nmt.send_command(0x80)  # pre-operational
        device_type = sdo.get(odx.DEVICE_TYPE)
        if device_type & 0xFFFF != 402:
            raise DriveConfigError(
                f"{joint} (node {spec.node_id}): device type 0x{device_type:08X} is not a CiA 402 drive"
            )
        modes = sdo.get(odx.SUPPORTED_MODES)
        if not modes & (1 << 9):
            raise DriveConfigError(
                f"{joint} (node {spec.node_id}): drive does not support cyclic synchronous torque "
                f"(supported modes 0x{modes:08X})"
            )
        sdo.set(odx.MODES_OF_OPERATION, 0, odx.MODE_CST)
        shown = sdo.get(odx.MODES_DISPLAY)
        if shown != odx.MODE_CST:
            raise DriveConfigError(
                f"{joint} (node {spec.node_id}): mode of operation is {shown}, expected cyclic "
                f"synchronous torque ({odx.MODE_CST})"
            )
        increments = sdo.get(odx.ENCODER_RESOLUTION, 1)
        motor_revs = sdo.get(odx.ENCODER_RESOLUTION, 2)
        if motor_revs == 0 or increments / motor_revs != spec.encoder_increments_per_rev:
            raise DriveConfigError(
                f"{joint} (node {spec.node_id}): encoder resolution {increments}/{motor_revs} "
                f"increments per motor revolution, the profile expects {spec.encoder_increments_per_rev}"
            )
        g_motor = sdo.get(odx.GEAR_RATIO, 1)
        g_shaft = sdo.get(odx.GEAR_RATIO, 2)
        want = gear_fraction(spec.gear_ratio)
        if g_shaft == 0 or abs(g_motor / g_shaft - spec.gear_ratio) > 1e-6 * spec.gear_ratio:
            raise DriveConfigError(
                f"{joint} (node {spec.node_id}): gear ratio {g_motor}:{g_shaft}, the profile "
                f"expects {want[0]}:{want[1]} ({spec.gear_ratio:g}:1)"
            )
        rated_mnm = sdo.get(odx.MOTOR_RATED_TORQUE)
        if abs(rated_mnm / 1000.0 - spec.motor_rated_torque_nm) > 0.0015:
            raise DriveConfigError(
                f"{joint} (node {spec.node_id}): motor rated torque {rated_mnm} mN·m, the profile "
                f"expects {spec.motor_rated_torque_nm * 1000:.0f} mN·m"
            )
        max_permille = min(0xFFFF, round(spec.peak_torque_nm / spec.joint_nm_per_permille))
        sdo.set(odx.MAX_TORQUE, 0, max_permille)
        self._max_permille[self._nodes.index(node)] = max_permille
        sdo.set(odx.QUICK_STOP_OPTION, 0, odx.QUICK_STOP_OPTION_SLOW_DOWN_STAY)
        cfg = self.config
        sdo.set(odx.PRODUCER_HEARTBEAT, 0, cfg.heartbeat_ms)
        consumer_timeout_ms = round(cfg.master_heartbeat_ms * 4)
        sdo.set(odx.CONSUMER_HEARTBEAT, 1, (cfg.master_node_id << 16) | consumer_timeout_ms)
        sdo.set(odx.COMM_CYCLE_PERIOD, 0, round(self._dt_s * 1e6))
        self._map_pdos(node)

    def _map_pdos(self, node: _Node) -> None:
        sid = node.spec.node_id
        sdo = node.sdo

        def write_map(
            comm: int, mapping: int, cob: int, entries: tuple[tuple[int, int], ...]
        ) -> None:
            sdo.set(comm, 1, cob | 0x80000000)  # disable while mapping
            sdo.set(mapping, 0, 0)
            for i, (index, bits) in enumerate(entries, start=1):
                sdo.set(mapping, i, (index << 16) | bits)
            sdo.set(mapping, 0, len(entries))
            sdo.set(comm, 2, 1)  # synchronous, every SYNC
            sdo.set(comm, 1, cob)

        write_map(0x1400, 0x1600, 0x200 + sid, _RPDO1)
        write_map(0x1800, 0x1A00, 0x180 + sid, _TPDO1)
        write_map(0x1801, 0x1A01, 0x280 + sid, _TPDO2)
        sdo.set(0x1802, 1, 0x80000380 + sid)  # TPDO3 unused

    def _subscribe_pdos(self, node: _Node) -> None:
        sid = node.spec.node_id

        def on_tpdo1(can_id: int, data: bytearray, timestamp: float) -> None:
            node.statusword, node.torque_permille, node.sensor_nm = _TPDO1_STRUCT.unpack(
                bytes(data)
            )
            self._arrived(node, 1)

        def on_tpdo2(can_id: int, data: bytearray, timestamp: float) -> None:
            node.position_inc, node.velocity_inc_s = _TPDO2_STRUCT.unpack(bytes(data))
            self._arrived(node, 2)

        self.network.subscribe(0x180 + sid, on_tpdo1)
        self.network.subscribe(0x280 + sid, on_tpdo2)

    def _arrived(self, node: _Node, which: int) -> None:
        with self._cycle:
            if which == 1 and not node.got_tpdo1:
                node.got_tpdo1 = True
                self._pending -= 1
            elif which == 2 and not node.got_tpdo2:
                node.got_tpdo2 = True
                self._pending -= 1
            if self._pending <= 0:
                self._cycle.notify_all()

    def _enable(self, node: _Node) -> None:
        sdo = node.sdo
        for cw, want in (
            (cia402.CW_SHUTDOWN, State402.READY_TO_SWITCH_ON),
            (cia402.CW_SWITCH_ON, State402.SWITCHED_ON),
            (cia402.CW_ENABLE_OPERATION, State402.OPERATION_ENABLED),
        ):
            sdo.set(odx.CONTROLWORD, 0, cw)
            state = cia402.decode_statusword(sdo.get(odx.STATUSWORD))
            if state is State402.FAULT:
                sdo.set(odx.CONTROLWORD, 0, cia402.CW_FAULT_RESET)
                sdo.set(odx.CONTROLWORD, 0, cw)
                state = cia402.decode_statusword(sdo.get(odx.STATUSWORD))
            if state is not want:
                raise DriveConfigError(
                    f"{node.spec.joint} (node {node.spec.node_id}): CiA 402 state is '{state.value}' "
                    f"after controlword 0x{cw:04X}, expected '{want.value}'"
                )

    def _make_hb_cb(self, node: _Node):
        def on_hb(state: int) -> None:
            node.last_heartbeat_s = time.monotonic()

        return on_hb

    def _make_emcy_cb(self, node: _Node):
        def on_emcy(err: canopen.emcy.EmcyError) -> None:
            if err.code & 0xFF00 == 0:
                return  # error reset
            name = EMCY_NAMES.get(err.code, f"emcy_0x{err.code:04X}")
            self._fault(
                name,
                f"{node.spec.joint} (node {node.spec.node_id}): EMCY 0x{err.code:04X} {err.get_desc()}",
                joint=node.spec.joint,
                value=float(err.code),
            )

        return on_emcy

    def read(self) -> DeviceState:
        faults = tuple(self._new_faults)
        self._new_faults.clear()
        return DeviceState(
            t_s=self._t_s,
            joint_names=self.joint_names,
            q_rad=self._q.copy(),
            qd_rad_s=self._qd.copy(),
            tau_nm=self._tau.copy(),
            faults=faults,
        )

    def command(self, torque_nm: FloatArray) -> None:
        torque = np.asarray(torque_nm, dtype=np.float64)
        if torque.shape != (len(self.specs),):
            raise ValueError(f"torque_nm must have shape ({len(self.specs)},), got {torque.shape}")
        if self._latched is not None:
            return  # no motion after a fault without an explicit reset()
        if not np.all(np.isfinite(torque)):
            self._fault("nan_command", "non-finite torque command", value=float("nan"))
            return
        permille = np.rint(torque / self._nm_per_permille())
        self._target_permille = np.clip(permille, -self._max_permille, self._max_permille).astype(
            np.int64
        )

    def _nm_per_permille(self) -> FloatArray:
        return np.array([s.joint_nm_per_permille for s in self.specs])

    def advance(self) -> None:
        cw = cia402.CW_QUICK_STOP if self._latched is not None else self._controlword
        with self._cycle:
            self._pending = 2 * len(self._nodes)
            for node in self._nodes:
                node.got_tpdo1 = node.got_tpdo2 = False
        try:
            for k, node in enumerate(self._nodes):
                target = 0 if self._latched is not None else int(self._target_permille[k])
                self.network.send_message(0x200 + node.spec.node_id, _RPDO1_STRUCT.pack(cw, target))
            self.sync_sent_s.append(time.monotonic()) if len(self.sync_sent_s) < 100_000 else None
            self.network.send_message(0x80, b"")
            self._send_heartbeat()
        except can.CanError as exc:
            self._fault("bus_off", f"CAN bus error, frames cannot be sent: {exc}")
            return
        with self._cycle:
            self._cycle.wait_for(lambda: self._pending <= 0, timeout=self.config.pdo_timeout_s)
        self._cycles += 1
        self._t_s = self._cycles * self._dt_s  # the SYNC instants are the sampling times
        self._decode_and_check()

    def _decode_and_check(self) -> None:
        now = time.monotonic()
        timeout_s = self.config.heartbeat_ms * self.config.heartbeat_timeout_factor / 1000.0
        for k, node in enumerate(self._nodes):
            spec = node.spec
            if now - node.last_heartbeat_s > timeout_s:
                self._fault(
                    "heartbeat_lost",
                    f"{spec.joint} (node {spec.node_id}): no heartbeat for "
                    f"{(now - node.last_heartbeat_s) * 1000:.0f} ms",
                    joint=spec.joint,
                    value=now - node.last_heartbeat_s,
                    limit=timeout_s,
                )
            if node.got_tpdo1 and node.got_tpdo2:
                node.missed_cycles = 0
            else:
                node.missed_cycles += 1
                if node.missed_cycles >= self.config.missed_cycles_fault:
                    self._fault(
                        "pdo_timeout",
                        f"{spec.joint} (node {spec.node_id}): no PDO for {node.missed_cycles} cycles",
                        joint=spec.joint,
                        value=float(node.missed_cycles),
                        limit=float(self.config.missed_cycles_fault),
                    )
                continue
            q = node.position_inc * spec.rad_per_increment
            qd = node.velocity_inc_s * spec.rad_per_increment
            tau = node.torque_permille * spec.joint_nm_per_permille
            if not math.isfinite(node.sensor_nm):
                self._fault(
                    "nan_state",
                    f"{spec.joint} (node {spec.node_id}): non-finite torque sensor value",
                    joint=spec.joint,
                    value=node.sensor_nm,
                )
            if abs(qd) > 3.0 * spec.max_speed_rad_s:
                self._fault(
                    "implausible_speed",
                    f"{spec.joint} (node {spec.node_id}): {qd:.2f} rad/s is implausible",
                    joint=spec.joint,
                    value=qd,
                    limit=3.0 * spec.max_speed_rad_s,
                )
            state = cia402.decode_statusword(node.statusword)
            if state is State402.FAULT and self._latched is None:
                self._fault(
                    "drive_fault", f"{spec.joint} (node {spec.node_id}): drive in fault state"
                )
            self._q[k], self._qd[k], self._tau[k] = q, qd, tau

    def _fault(
        self,
        code: str,
        message: str,
        *,
        joint: str | None = None,
        value: float | None = None,
        limit: float | None = None,
    ) -> None:
        if self._latched is not None and any(
            f.code == code and f.joint == joint for f in self.fault_log[-20:]
        ):
            return  # a fault that persists while latched is recorded once
        event = FaultEvent(
            code=code,
            message=message,
            t_s=time.monotonic() - self._t0,
            joint=joint,
            value=value,
            limit=limit,
        )
        self.fault_log.append(event)
        self._new_faults.append(event)
        if self._latched is None:
            self._latched = event
            self._quick_stop_all()

    def _quick_stop_all(self) -> None:
        self._target_permille[:] = 0
        for node in self._nodes:
            # If the bus is gone, the drives' own consumer-heartbeat timeout stops them.
            with contextlib.suppress(can.CanError):
                self.network.send_message(
                    0x200 + node.spec.node_id, _RPDO1_STRUCT.pack(cia402.CW_QUICK_STOP, 0)
                )

    def estop(self) -> None:
        """Quick stop (0x605A) on every drive; latched until ``reset()``."""
        if self._latched is None:
            self._fault("estop", "emergency stop: quick stop on every drive")
        else:
            self._quick_stop_all()

    def reset(self) -> None:
        """Explicit reset after a fault or e-stop: fault reset and re-enable every drive."""
        self._latched = None
        self._target_permille[:] = 0
        for node in self._nodes:
            sdo = node.sdo
            sdo.set(odx.CONTROLWORD, 0, cia402.CW_DISABLE_VOLTAGE)
            sdo.set(odx.CONTROLWORD, 0, cia402.CW_FAULT_RESET)
            sdo.set(odx.CONTROLWORD, 0, 0)
            self._enable(node)
            self._send_heartbeat(force=True)
            node.last_heartbeat_s = time.monotonic()
            node.missed_cycles = 0

    def close(self) -> None:
        try:
            if self._started:
                self._quick_stop_all()
        finally:
            if self.network.bus is not None:
                self.network.disconnect()
            self._started = False
