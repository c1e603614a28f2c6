"""The NOD-H line protocol: host PC ↔ the exoskeleton's microcontroller (paper 003).

Paper 003's NOD-H reads four potentiometers (hip and knee of both legs) and drives the affected
leg's two DC gear-motors through a dual H-bridge from an Arduino Mega. The host talks to it over
a serial line, 1 000 000 baud, 8N1, ASCII lines ending in ``\\n``, each closed by ``*`` and an
NMEA-style checksum (XOR of every byte before ``*``, two upper-case hex digits):

host → board
  ``C <seq> <i_hip_ma> <i_knee_ma>*CS``  one control period: motor current set-points in mA
                                         (signed); the board's current loop (H-bridge with
                                         current sense) tracks them within the supply voltage;
                                         the board answers ``S``
  ``E*CS``                               e-stop: both bridges off and braked, latched
  ``R*CS``                               reset a latched e-stop / watchdog / over-current
  ``W <mass_dkg>*CS``                    the patient's mass typed in (0.1 kg), as on the keypad

board → host
  ``S <seq> <adc0> <adc1> <adc2> <adc3> <flags>*CS``  after each ``C`` (and ``E``/``R``/``W``):
      10-bit potentiometer readings, affected hip, affected knee, healthy hip, healthy knee;
      flags: bit 0 e-stop latched, bit 1 watchdog tripped (no ``C`` for 100 ms), bit 2
      over-current, bit 3 checksum error on the last line received.

Potentiometers: 0…1023 over −150°…+150° (single-turn, 300°), 0° at 511.5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

ADC_FULL_SCALE = 1023
POT_SPAN_RAD = math.radians(300.0)
FLAG_ESTOP = 1 << 0
FLAG_WATCHDOG = 1 << 1
FLAG_OVER_CURRENT = 1 << 2
FLAG_BAD_CHECKSUM = 1 << 3
WATCHDOG_S = 0.100
BAUD = 1_000_000


class ProtocolError(ValueError):
    """A line that is not a valid NOD-H message (bad checksum, field or shape)."""


def checksum(body: str) -> str:
    value = 0
    for byte in body.encode("ascii"):
        value ^= byte
    return f"{value:02X}"


def frame(body: str) -> bytes:
    return f"{body}*{checksum(body)}\n".encode("ascii")


def unframe(line: bytes) -> list[str]:
    """The fields of a line, after checking its checksum."""
    try:
        text = line.decode("ascii").strip()
    except UnicodeDecodeError as exc:
        raise ProtocolError("non-ASCII bytes on the line") from exc
    body, star, cs = text.rpartition("*")
    if not star or len(cs) != 2:
        raise ProtocolError(f"no checksum in {text!r}")
    if checksum(body) != cs.upper():
        raise ProtocolError(f"checksum mismatch in {text!r}")
    return body.split()


def adc_from_rad(angle_rad: float) -> int:
    code = round((angle_rad / POT_SPAN_RAD + 0.5) * ADC_FULL_SCALE)
    return min(max(code, 0), ADC_FULL_SCALE)


def rad_from_adc(code: int) -> float:
    return (code / ADC_FULL_SCALE - 0.5) * POT_SPAN_RAD


@dataclass(frozen=True)
class StatusLine:
    seq: int
    adc: tuple[int, int, int, int]
    flags: int

    def encode(self) -> bytes:
        return frame(f"S {self.seq} {' '.join(str(a) for a in self.adc)} {self.flags}")

    @classmethod
    def decode(cls, line: bytes) -> StatusLine:
        fields = unframe(line)
        if len(fields) != 7 or fields[0] != "S":
            raise ProtocolError(f"not a status line: {fields!r}")
        try:
            seq, a0, a1, a2, a3, flags = (int(f) for f in fields[1:])
        except ValueError as exc:
            raise ProtocolError(f"non-integer field in {fields!r}") from exc
        if not all(0 <= a <= ADC_FULL_SCALE for a in (a0, a1, a2, a3)):
            raise ProtocolError(f"ADC reading out of range in {fields!r}")
        return cls(seq, (a0, a1, a2, a3), flags)


@dataclass(frozen=True)
class DcMotor:
    """A brushed DC gear-motor behind an H-bridge (defaults: 24 V RE 35-class, 300:1)."""

    gear_ratio: float = 300.0
    kt_nm_per_a: float = 0.025  # = back-EMF constant in V·s/rad (SI)
    resistance_ohm: float = 0.6
    supply_v: float = 24.0
    current_limit_a: float = 20.0

    def current_for(self, joint_torque_nm: float) -> float:
        """Motor current (A) that makes ``joint_torque_nm`` at the joint."""
        return joint_torque_nm / (self.gear_ratio * self.kt_nm_per_a)

    def torque_nm(self, current_a: float) -> float:
        return self.gear_ratio * self.kt_nm_per_a * current_a

    def reachable_current_a(self, current_a: float, joint_speed_rad_s: float) -> float:
        """The current the bridge can drive at this speed: the supply voltage less back-EMF."""
        back_emf_v = self.kt_nm_per_a * self.gear_ratio * joint_speed_rad_s
        hi = (self.supply_v - back_emf_v) / self.resistance_ohm
        lo = (-self.supply_v - back_emf_v) / self.resistance_ohm
        return min(max(current_a, lo), hi)
