"""``ExoDevice`` for paper 003's NOD-H over its serial line (see ``protocol``).

Torque commands become motor-current set-points (the board's current loop tracks them); the four potentiometers give
both legs' hip and knee angles (the healthy leg is the mirror-therapy source), speeds are their
filtered derivative. A missing or corrupt answer, a board flag (watchdog, over-current) or a
non-finite command safe-stops (``E``) and latches a fault until ``reset()``. The first period
after ``start()`` re-arms the board (``R``) when the host took longer than the watchdog to begin.
"""

from __future__ import annotations

import math
import time

import numpy as np
import serial

from hardware.nodh_serial import protocol as p
from therapy.device import DeviceState, FaultEvent, FloatArray, SafeContext


class NodhSerialExo(SafeContext):
    def __init__(
        self,
        port: str,
        *,
        affected_side: str = "right",
        motors: tuple[p.DcMotor, p.DcMotor] = (p.DcMotor(), p.DcMotor()),
        patient_mass_kg: float | None = None,
        dt_s: float = 0.001,
        reply_timeout_s: float = 0.02,
        missed_replies_fault: int = 3,
        speed_filter_hz: float = 30.0,
    ) -> None:
        if affected_side not in ("left", "right"):
            raise ValueError(f"affected_side must be left or right, got {affected_side!r}")
        self.port = port
        self.affected_side = affected_side
        healthy = "left" if affected_side == "right" else "right"
        self._adc_joints = tuple(
            f"{s}_{j}" for s in (affected_side, healthy) for j in ("hip_flexion", "knee_flexion")
        )
        self._names = tuple(
            f"{s}_{j}" for s in ("left", "right") for j in ("hip_flexion", "knee_flexion")
        )
        self._order = [self._adc_joints.index(n) for n in self._names]
        self.motors = motors
        self.patient_mass_kg = patient_mass_kg
        self._dt_s = dt_s
        self.reply_timeout_s = reply_timeout_s
        self.missed_replies_fault = missed_replies_fault
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * speed_filter_hz * dt_s)
        self._serial: serial.Serial | None = None
        self._rx = b""
        self._seq = 0
        self._missed = 0
        self._q = np.zeros(4)
        self._qd = np.zeros(4)
        self._tau = np.zeros(4)
        self._cmd = np.zeros(2)
        self._t0 = time.monotonic()
        self._last_io_s = self._t0  # when the last line went to the board
        self._latched: FaultEvent | None = None
        self._new_faults: list[FaultEvent] = []
        self.fault_log: list[FaultEvent] = []
        self.board_flags = 0

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._names

    @property
    def actuated_joint_names(self) -> tuple[str, ...]:
        return self._adc_joints[:2]

    @property
    def dt_s(self) -> float:
        return self._dt_s

    @property
    def faulted(self) -> FaultEvent | None:
        return self._latched

    def start(self) -> None:
        self._serial = serial.Serial(self.port, baudrate=p.BAUD, timeout=self.reply_timeout_s)
        self._serial.reset_input_buffer()
        # Start-up handshake: generous time-outs (the board may still be booting).
        self._transact(p.frame("R"), timeout_s=1.0)
        if self.patient_mass_kg is not None:
            self._transact(p.frame(f"W {round(self.patient_mass_kg * 10)}"), timeout_s=1.0)
        status = self._transact(p.frame("C 0 0 0"), 0, timeout_s=1.0)
        if status is None:
            raise RuntimeError(f"NOD-H board on {self.port} does not answer")
        angles = self._angles(status)
        self._q[:] = angles
        self._qd[:] = 0.0

    def _angles(self, status: p.StatusLine) -> FloatArray:
        raw = np.array([p.rad_from_adc(a) for a in status.adc])
        return raw[self._order]

    def _readline(self, deadline_s: float) -> bytes | None:
        # pyserial's readline() reads one byte per system call; buffer whole chunks instead.
        assert self._serial is not None
        while b"\n" not in self._rx:
            remaining = deadline_s - time.monotonic()
            if remaining <= 0:
                return None
            self._serial.timeout = remaining
            chunk = self._serial.read(max(1, self._serial.in_waiting))
            if not chunk:
                return None
            self._rx += chunk
        line, _, self._rx = self._rx.partition(b"\n")
        return line + b"\n"

    def _transact(
        self, line: bytes, seq: int | None = None, timeout_s: float | None = None
    ) -> p.StatusLine | None:
        """Send ``line``; the board's answer (the one for ``seq``; late answers are dropped)."""
        assert self._serial is not None
        deadline = time.monotonic() + (timeout_s or self.reply_timeout_s)
        self._last_io_s = time.monotonic()
        try:
            self._serial.write(line)
            while True:
                reply = self._readline(deadline)
                if reply is None:
                    return None
                status = p.StatusLine.decode(reply)
                if seq is None or status.seq == seq:
                    return status
        except serial.SerialException as exc:
            self._fault("serial_error", f"serial line {self.port}: {exc}")
        except p.ProtocolError as exc:
            self._fault("protocol_error", f"NOD-H board: {exc}")
        return None

    def read(self) -> DeviceState:
        faults = tuple(self._new_faults)
        self._new_faults.clear()
        return DeviceState(
            t_s=self._seq * self._dt_s,
            joint_names=self._names,
            q_rad=self._q.copy(),
            qd_rad_s=self._qd.copy(),
            tau_nm=self._tau.copy(),
            faults=faults,
        )

    def command(self, torque_nm: FloatArray) -> None:
        torque = np.asarray(torque_nm, dtype=np.float64)
        if torque.shape != (2,):
            raise ValueError(f"torque_nm must have shape (2,), got {torque.shape}")
        if self._latched is not None:
            return
        if not np.all(np.isfinite(torque)):
            self._fault("nan_command", "non-finite torque command")
            return
        self._cmd = torque

    def advance(self) -> None:
        if self._seq == 0 and time.monotonic() - self._last_io_s > p.WATCHDOG_S / 2:
            # The session may plan for longer than the board's watchdog between start() and
            # its first period (no current was ever set): re-arm the board as start() did.
            self._transact(p.frame("R"), timeout_s=1.0)
        self._seq += 1
        act = [self._names.index(j) for j in self.actuated_joint_names]
        current_ma = [0, 0]
        if self._latched is None:
            for k in range(2):
                current_ma[k] = round(self.motors[k].current_for(float(self._cmd[k])) * 1000)
        status = self._transact(
            p.frame(f"C {self._seq} {current_ma[0]} {current_ma[1]}"), self._seq
        )
        if status is None:
            self._missed += 1
            if self._missed >= self.missed_replies_fault:
                self._fault(
                    "board_timeout",
                    f"NOD-H board: no answer for {self._missed} periods",
                    value=float(self._missed),
                    limit=float(self.missed_replies_fault),
                )
            return
        self._missed = 0
        self.board_flags = status.flags
        for flag, code in (
            (p.FLAG_WATCHDOG, "board_watchdog"),
            (p.FLAG_OVER_CURRENT, "over_current"),
        ):
            if status.flags & flag:
                self._fault(code, f"NOD-H board reports {code.replace('_', ' ')}")
        q = self._angles(status)
        qd_raw = (q - self._q) / self._dt_s
        self._qd += self._alpha * (qd_raw - self._qd)
        self._q = q
        for k in range(2):
            self._tau[act[k]] = self.motors[k].torque_nm(current_ma[k] / 1000.0)

    def _fault(self, code: str, message: str, **kw: float) -> None:
        if self._latched is not None and self._latched.code == code:
            return
        event = FaultEvent(code=code, message=message, t_s=time.monotonic() - self._t0, **kw)  # type: ignore[arg-type]
        self.fault_log.append(event)
        self._new_faults.append(event)
        if self._latched is None:
            self._latched = event
            self._send_estop()

    def _send_estop(self) -> None:
        # Wait for the board's acknowledgement; if the line is gone, the board's own watchdog
        # stops the motors.
        if self._serial is not None:
            self._transact(p.frame("E"), -1, timeout_s=0.1)

    def estop(self) -> None:
        if self._latched is None:
            self._fault("estop", "emergency stop: H-bridges off")
        else:
            self._send_estop()

    def reset(self) -> None:
        self._latched = None
        self._missed = 0
        self._cmd = np.zeros(2)
        self._transact(p.frame("R"))

    def close(self) -> None:
        if self._serial is not None:
            self._send_estop()
            self._serial.close()
            self._serial = None
