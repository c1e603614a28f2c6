"""An emulated NOD-H board on a pseudo-terminal, whose motors and potentiometers are a simulation.

The board runs in a thread on the master side of a pty: each ``C`` line applies the H-bridge
duties to the simulated affected leg (current loop within the supply voltage, DC motor model, current limit), steps the simulation one
control period and answers ``S`` with the four potentiometers (10-bit). It trips its watchdog
(bridges off) when no ``C`` arrives for 50 ms, latches an e-stop on ``E`` and clears both on
``R`` — the firmware behaviour the driver is tested against.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty

import numpy as np

from hardware.nodh_serial import protocol as p
from therapy.device import ExoDevice


class EmulatedBoard:
    def __init__(
        self, device: ExoDevice, motors: tuple[p.DcMotor, p.DcMotor], *, affected_side: str
    ) -> None:
        healthy = "left" if affected_side == "right" else "right"
        names = list(device.joint_names)
        self._adc_index = [
            names.index(f"{side}_{j}")
            for side in (affected_side, healthy)
            for j in ("hip_flexion", "knee_flexion")
        ]
        if len(device.actuated_joint_names) != 2:
            raise ValueError("the NOD-H board drives exactly two joints (hip, knee)")
        self._act_index = [names.index(j) for j in device.actuated_joint_names]
        self.device = device
        self.motors = motors
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)
        self.port = os.ttyname(self._slave_fd)
        self.flags = 0
        self.mass_kg: float | None = None
        self.silent = False  # fault injection: the board stops answering (cable pulled)
        self.corrupt_replies = False  # fault injection: noise on the line
        self.lines_received = 0
        self._last_command_s = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="nodh-board", daemon=True)

    def start(self) -> None:
        self.device.start()
        self._last_command_s = time.monotonic()
        self._thread.start()

    def close(self) -> None:
        """Stop the board and close the pty; a second call does nothing."""
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        os.close(self.master_fd)
        os.close(self._slave_fd)

    def _reply(self, seq: int) -> None:
        if self.silent:
            return
        q = self.device.read().q_rad
        adc = tuple(p.adc_from_rad(float(q[i])) for i in self._adc_index)
        line = p.StatusLine(seq, adc, self.flags).encode()  # type: ignore[arg-type]
        if self.corrupt_replies:
            line = line.replace(b" ", b"  ", 1)[:-4] + b"00\n"
        os.write(self.master_fd, line)

    def _step(self, currents_a: tuple[float, float]) -> None:
        state = self.device.read()
        torques = np.zeros(2)
        if not self.flags & (p.FLAG_ESTOP | p.FLAG_WATCHDOG | p.FLAG_OVER_CURRENT):
            for k, (motor, target_a) in enumerate(zip(self.motors, currents_a, strict=True)):
                if abs(target_a) > motor.current_limit_a:
                    self.flags |= p.FLAG_OVER_CURRENT
                    torques[:] = 0.0
                    break
                speed = float(state.qd_rad_s[self._act_index[k]])
                torques[k] = motor.torque_nm(motor.reachable_current_a(target_a, speed))
        self.device.command(torques)
        self.device.advance()

    def _handle(self, line: bytes) -> None:
        self.lines_received += 1
        try:
            fields = p.unframe(line)
        except p.ProtocolError:
            self.flags |= p.FLAG_BAD_CHECKSUM
            return
        self.flags &= ~p.FLAG_BAD_CHECKSUM
        kind = fields[0] if fields else ""
        if kind == "C" and len(fields) == 4:
            self._last_command_s = time.monotonic()
            seq = int(fields[1])
            self._step((int(fields[2]) / 1000.0, int(fields[3]) / 1000.0))
            self._reply(seq)
        elif kind == "E":
            self.flags |= p.FLAG_ESTOP
            self._reply(-1)
        elif kind == "R":
            self.flags &= ~(p.FLAG_ESTOP | p.FLAG_WATCHDOG | p.FLAG_OVER_CURRENT)
            self._last_command_s = time.monotonic()
            self._reply(-1)
        elif kind == "W" and len(fields) == 2:
            self.mass_kg = int(fields[1]) / 10.0
            self._reply(-1)

    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master_fd], [], [], 0.005)
            if time.monotonic() - self._last_command_s > p.WATCHDOG_S:
                self.flags |= p.FLAG_WATCHDOG
            if not ready:
                continue
            try:
                chunk = os.read(self.master_fd, 4096)
            except OSError:
                return
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                if line.strip():
                    self._handle(line)
