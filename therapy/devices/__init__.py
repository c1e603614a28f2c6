"""The five source exoskeletons as data: one TOML file per device, read into a ``DeviceProfile``.

``list_devices()`` names them; ``load_device(name)`` reads ``<name>.toml`` next to this module.
A profile describes ONE leg (the right leg's D-H table; the left leg is its mirror image) in
chain order, with joint coordinates in the clinical convention (hip flexion, knee flexion,
ankle dorsiflexion, hip abduction, internal rotation, pronation positive; 0 = standing).

``profile.chain(patient, side)`` builds the ``DHChain`` of one leg:

- base frame at the hip joint centre with the world axes (x forward, y left, z up), tool frame
  on the sole below the ankle (x toward the toes, y left, z up): the foot frame of CONTRACTS.md;
- D-H lengths bound to the patient's segment lengths (``"thigh"``, ``"-shank"``, ...),
  clamped to the device's adjustable range;
- each link carries the body segments it moves (patient anthropometrics + the exo's own link
  mass, a uniform bar along the segment), placed from the standing pose, so the mass data do
  not depend on how the D-H frames happen to be oriented;
- ``side="left"`` mirrors the leg in the sagittal plane (y → −y) with the same clinical
  coordinates: every revolute axis is re-oriented so that the D-H joint angle stays the
  clinical angle (see ``_mirror_links``). In world terms the sagittal axes (flexion,
  dorsiflexion) are the same for both legs and the frontal/transverse ones (abduction,
  rotation, pronation) flip sign: ``JointSpec.axis_world(side)``.

Patients are mappings or objects with ``height_m``, ``mass_kg`` and optionally ``rom_rad``
(joint name → (lo, hi) overrides, clipped to the mechanical limits), ``affected_side`` and
``anthropometrics`` (method name).
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from therapy.anthropometrics import (
    ANKLE_FROM_HEEL_FRAC,
    SEGMENT_NAMES,
    ankle_height_m,
    check_patient_size,
    segment_parameters,
)
from therapy.friction import FrictionParams
from therapy.kinematics import DHChain, DHLink

FloatArray = NDArray[np.float64]

_DIR = Path(__file__).resolve().parent
_LENGTH_NAMES = (*SEGMENT_NAMES, "ankle_height")
_TERM = re.compile(r"([+-]?)(?:(\d+(?:\.\d*)?|\.\d+)\*)?([a-z_]+)")
_MIRROR = np.diag([1.0, -1.0, 1.0, 1.0])
_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])  # Rx(pi)

__all__ = [
    "ActuatorSpec",
    "DHRow",
    "DeviceProfile",
    "JointSpec",
    "list_devices",
    "load_device",
]


# --------------------------------------------------------------------------- data classes
@dataclass(frozen=True)
class ActuatorSpec:
    """Drive of one joint (joint-side torques and speed; rotor inertia on the motor side)."""

    motor: str
    gear_ratio: float
    rated_torque_nm: float
    peak_torque_nm: float
    max_speed_rad_s: float
    rotor_inertia_kgm2: float
    kind: str = "electric"  # "electric" | "hydraulic"
    note: str = ""

    @property
    def reflected_inertia_kgm2(self) -> float:
        """Rotor inertia seen at the joint: J·N²."""
        return self.rotor_inertia_kgm2 * self.gear_ratio**2


@dataclass(frozen=True)
class DHRow:
    """One modified/standard D-H row; lengths may be bound to segment names ("-thigh")."""

    a: float | str
    alpha_rad: float
    d: float | str
    offset_rad: float = 0.0
    theta_rad: float = 0.0  # fixed angle of a prismatic joint


@dataclass(frozen=True)
class JointSpec:
    """One joint of one leg, clinical coordinates (rad, or m for a prismatic joint)."""

    name: str
    kind: str
    mech_limit_rad: tuple[float, float]
    rom_rad: tuple[float, float]
    actuated: bool
    actuator: ActuatorSpec | None
    friction: FrictionParams
    spring_k_nm_per_rad: float
    spring_rest_rad: float
    axis_right: tuple[float, float, float]  # world axis at standing, right leg
    dh: DHRow
    segments: tuple[str, ...] = ()  # body segments this link carries
    coupling: str = ""  # e.g. "knee_eq1": a passive joint driven by another joint
    note: str = ""

    def axis_world(self, side: str = "right") -> tuple[float, float, float]:
        """World axis at the standing pose for positive motion of this joint.

        The left leg is the mirror image: a rotation about ``a`` mirrors to one about
        ``-M·a`` (M: y → −y), so x and z components flip and y stays; a translation along
        ``a`` mirrors to one along ``M·a``.
        """
        _check_side(side)
        ax, ay, az = self.axis_right
        if side == "right":
            return (ax, ay, az)
        if self.kind == "prismatic":
            return (ax, -ay, az)
        return (-ax, ay, -az)

    @property
    def plane(self) -> str:
        """Anatomical plane of the motion: sagittal (axis y), frontal (axis x), transverse
        (axis z); ``"axial"`` for a translation."""
        if self.kind == "prismatic":
            return "axial"
        i = int(np.argmax(np.abs(self.axis_right)))
        return ("frontal", "sagittal", "transverse")[i]

    @property
    def left_axis_sign(self) -> float:
        """+1 where the left leg's world axis equals the right's (sagittal), −1 where it is
        reversed (frontal and transverse rotations), for the same clinical angle."""
        right = np.asarray(self.axis_right)
        return float(np.dot(right, self.axis_world("left")) / np.dot(right, right))

    def spring_torque_nm(self, q: FloatArray | float) -> FloatArray:
        """Torque of the passive spring on the joint (restoring: −K·(q − q_rest))."""
        return -self.spring_k_nm_per_rad * (np.asarray(q, dtype=np.float64) - self.spring_rest_rad)


@dataclass(frozen=True, eq=False)
class DeviceProfile:
    """One device. See the module docstring; built by :func:`load_device`."""

    name: str
    title: str
    paper: str
    reference: str
    joints: tuple[JointSpec, ...]
    actuated_legs: str  # "both" | "affected"
    convention: str
    anthropometrics_method: str
    segment_length_range_m: Mapping[str, tuple[float, float]]
    default_segment_lengths_m: Mapping[str, float]
    exo_link_mass_kg: Mapping[str, float]
    reference_patient: Mapping[str, float]
    gains: Mapping[str, Mapping[str, Any]]
    base: FloatArray = field(repr=False)
    tool: FloatArray = field(repr=False)
    tool_expr: tuple[float | str, float | str, float | str] = (0.0, 0.0, 0.0)
    features: Mapping[str, Any] = field(default_factory=dict)
    notes: str = ""

    # -- names -------------------------------------------------------------------------
    @property
    def leg_joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def n(self) -> int:
        return len(self.joints)

    @property
    def actuated_leg_joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints if j.actuated)

    def joint(self, name: str) -> JointSpec:
        for j in self.joints:
            if j.name == name:
                return j
        raise ValueError(f"device {self.name!r} has no joint {name!r}")

    def device_joint_names(self) -> tuple[str, ...]:
        """Left leg first, then right, each in chain order (``DeviceState.joint_names``)."""
        return tuple(f"{s}_{n}" for s in ("left", "right") for n in self.leg_joint_names)

    def linear_joint_names(self) -> tuple[str, ...]:
        """Device joints that slide (prismatic: metres, not radians), both legs."""
        return tuple(
            f"{s}_{j.name}" for s in ("left", "right") for j in self.joints if j.kind == "prismatic"
        )

    def actuated_joint_names(self, affected_side: str = "right") -> tuple[str, ...]:
        """Driven joints of the device: both legs, or only the affected leg (paper 003)."""
        sides = self.actuated_sides(affected_side)
        return tuple(
            f"{s}_{j.name}"
            for s in ("left", "right")
            if s in sides
            for j in self.joints
            if j.actuated
        )

    def actuated_sides(self, affected_side: str = "right") -> tuple[str, ...]:
        if self.actuated_legs == "both":
            return ("left", "right")
        if affected_side not in ("left", "right"):
            raise ValueError(
                f"affected_side must be 'left' or 'right' for device {self.name!r} "
                f"(it drives only the affected leg), got {affected_side!r}"
            )
        return (affected_side,)

    # -- patient binding ---------------------------------------------------------------
    def _method(self, patient: Any) -> str:
        m = _patient_get(patient, "anthropometrics", None)
        return str(m) if m else self.anthropometrics_method

    def segment_lengths_m(self, patient: Any = None) -> dict[str, float]:
        """Device link lengths for a patient: segment lengths clamped to the adjustable range
        (the paper's defaults when ``patient`` is None). Keys: thigh, shank, foot,
        ankle_height."""
        if patient is None:
            return dict(self.default_segment_lengths_m)
        h, m = _patient_size(patient)
        method = self._method(patient)
        segs = segment_parameters(h, m, method)
        raw = {name: segs[name].length_m for name in SEGMENT_NAMES}
        raw["ankle_height"] = ankle_height_m(h, method)
        out: dict[str, float] = {}
        for key, value in raw.items():
            lo, hi = self.segment_length_range_m.get(key, (-math.inf, math.inf))
            out[key] = float(min(max(value, lo), hi))
        return out

    def rom_rad(self, patient: Any = None) -> dict[str, tuple[float, float]]:
        """Range of motion per joint: the patient's overrides (clipped to the mechanical
        limits), else the device default (Table 4)."""
        overrides = _patient_get(patient, "rom_rad", None) or {}
        if not isinstance(overrides, Mapping):
            raise ValueError("rom_rad must map joint names to (lo, hi)")
        out: dict[str, tuple[float, float]] = {}
        for j in self.joints:
            lo, hi = j.rom_rad
            if j.name in overrides:
                try:
                    lo, hi = (float(v) for v in overrides[j.name])
                except (TypeError, ValueError):
                    raise ValueError(f"rom_rad[{j.name!r}] must be (lo, hi) in rad") from None
                if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                    raise ValueError(f"rom_rad[{j.name!r}] must be finite with lo <= hi")
                mlo, mhi = j.mech_limit_rad
                lo, hi = max(lo, mlo), min(hi, mhi)
                if lo > hi:
                    raise ValueError(f"rom_rad[{j.name!r}] lies outside the mechanical limits")
            out[j.name] = (lo, hi)
        for name in overrides:
            if name not in out:
                raise ValueError(f"rom_rad names an unknown joint {name!r} of {self.name!r}")
        return out

    def segment_bodies(self, patient: Any = None) -> dict[str, dict[str, Any]]:
        """Per segment: human mass/inertia/com and the exo link mass used by ``chain``."""
        lengths = self.segment_lengths_m(patient)
        p = self.reference_patient if patient is None else patient
        h, m = _patient_size(p)
        segs = segment_parameters(h, m, self._method(p))
        out: dict[str, dict[str, Any]] = {}
        for name in SEGMENT_NAMES:
            s = segs[name]
            scale = lengths[name] / s.length_m  # the device sets the working length
            out[name] = {
                "human_mass_kg": s.mass_kg,
                "exo_mass_kg": float(self.exo_link_mass_kg.get(name, 0.0)),
                "length_m": lengths[name],
                "com_m": s.com_m * scale,
                "inertia_kgm2": np.asarray(s.inertia_kgm2) * scale**2,
            }
        return out

    def knee_displacement_m(self, knee_flexion_rad: FloatArray | float) -> FloatArray:
        """Paper 002 eq. (1): passive knee translation (m) for a knee angle, 0 at 0 rad."""
        coeffs = self.features.get("knee_displacement_poly_mm_deg")
        if coeffs is None:
            raise ValueError(f"device {self.name!r} has no coupled knee displacement")
        deg = np.degrees(np.asarray(knee_flexion_rad, dtype=np.float64))
        mm = np.polyval(coeffs, deg) - coeffs[-1]
        return np.asarray(mm * 1e-3, dtype=np.float64)

    def coupled_q(self, q: FloatArray) -> FloatArray:
        """Fill passive coupled joints of ``q`` ((n,) or (T, n), leg chain order) from the
        joints that drive them (knee displacement from knee flexion)."""
        out = np.array(q, dtype=np.float64, copy=True)
        names = self.leg_joint_names
        for i, j in enumerate(self.joints):
            if j.coupling == "knee_eq1":
                out[..., i] = self.knee_displacement_m(out[..., names.index("knee_flexion")])
        return out

    # -- the chain ---------------------------------------------------------------------
    def chain(self, patient: Any = None, side: str = "right") -> DHChain:
        """The ``DHChain`` of one leg (base at the hip, tool on the sole), clinical q."""
        _check_side(side)
        lengths = self.segment_lengths_m(patient)
        rom = self.rom_rad(patient)
        geo = [
            DHLink(
                a=_eval(j.dh.a, lengths),
                alpha=j.dh.alpha_rad,
                d=_eval(j.dh.d, lengths),
                offset=j.dh.offset_rad,
                kind="prismatic" if j.kind == "prismatic" else "revolute",
                theta=j.dh.theta_rad,
                qlim=rom[j.name],
                name=j.name,
            )
            for j in self.joints
        ]
        tool = self.tool.copy()
        tool[:3, 3] = [_eval(v, lengths) for v in self.tool_expr]
        base = self.base.copy()
        if side == "left":
            geo, base, tool = _mirror_links(geo, base, tool)
        bare = DHChain(geo, self.convention, base=base, tool=tool)  # type: ignore[arg-type]
        frames0 = bare.fk_all(bare.qz)[1:]
        bodies = self.segment_bodies(patient)
        hip = bare.base[:3, 3]
        links: list[DHLink] = []
        for i, j in enumerate(self.joints):
            parts = [_segment_world(name, bodies[name], hip, lengths) for name in j.segments]
            mass, com_w, inertia_w = _combine(parts)
            r, p = frames0[i][:3, :3], frames0[i][:3, 3]
            links.append(
                DHLink(
                    a=geo[i].a,
                    alpha=geo[i].alpha,
                    d=geo[i].d,
                    offset=geo[i].offset,
                    kind=geo[i].kind,
                    theta=geo[i].theta,
                    qlim=geo[i].qlim,
                    name=geo[i].name,
                    mass=mass,
                    com=r.T @ (com_w - p) if mass > 0 else (0.0, 0.0, 0.0),
                    inertia=_sym(r.T @ inertia_w @ r),
                )
            )
        named = {"stand": np.zeros(self.n)}
        return DHChain(
            links,
            self.convention,  # type: ignore[arg-type]
            base=bare.base,
            tool=bare.tool,
            named=named,
        )


# --------------------------------------------------------------------------- helpers
def _check_side(side: str) -> None:
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")


def _patient_get(patient: Any, key: str, default: Any) -> Any:
    if patient is None:
        return default
    if isinstance(patient, Mapping):
        return patient.get(key, default)
    return getattr(patient, key, default)


def _patient_size(patient: Any) -> tuple[float, float]:
    h = _patient_get(patient, "height_m", None)
    m = _patient_get(patient, "mass_kg", None)
    if h is None:
        raise ValueError("patient needs height_m")
    if m is None:
        raise ValueError("patient needs mass_kg")
    return check_patient_size(h, m)


def _eval(expr: float | str, lengths: Mapping[str, float]) -> float:
    """A D-H entry: a number, or a sum of ``[sign][factor*]name`` segment-length terms
    (``"thigh"``, ``"-shank"``, ``"shank + ankle_height"``, ``"0.5*foot"``)."""
    if isinstance(expr, int | float):
        return float(expr)
    text = expr.replace(" ", "")
    terms = _TERM.findall(text)
    if not terms or "".join("".join(t) for t in terms) != text.replace("*", ""):
        raise ValueError(f"bad D-H length expression {expr!r} (use e.g. 'thigh', '-shank')")
    total = 0.0
    for sign, factor, name in terms:
        if name not in lengths:
            raise ValueError(f"D-H length expression {expr!r} names unknown length {name!r}")
        total += (-1.0 if sign == "-" else 1.0) * (float(factor) if factor else 1.0) * lengths[name]
    return total


def _segment_world(
    name: str, body: Mapping[str, Any], hip: FloatArray, lengths: Mapping[str, float]
) -> tuple[float, FloatArray, FloatArray]:
    """World mass, com and inertia of one segment (human + exo bar) at the standing pose.

    Standing, thigh and shank hang along −z; the foot points along +x, its heel
    ``ANKLE_FROM_HEEL_FRAC``·length behind the ankle, its com half the ankle height below it. Segment frame axes (x long, y medio-lateral,
    z = x × y) in world: thigh/shank (−z, y, x); foot (x, y, z).
    """
    down = np.array([0.0, 0.0, -1.0])
    knee = hip + down * lengths["thigh"]
    ankle = knee + down * lengths["shank"]
    length = float(body["length_m"])
    if name == "thigh":
        start, axis, rot = hip, down, np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
        offset = np.zeros(3)
    elif name == "shank":
        start, axis, rot = knee, down, np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
        offset = np.zeros(3)
    else:  # the foot is measured from the heel, behind the ankle
        axis, rot = np.array([1.0, 0.0, 0.0]), np.eye(3)
        start = ankle - axis * ANKLE_FROM_HEEL_FRAC * length
        offset = down * 0.5 * lengths["ankle_height"]
    # columns of rot: the segment frame's axes in world
    human_com = start + axis * float(body["com_m"]) + offset
    human_inertia = rot @ np.asarray(body["inertia_kgm2"]) @ rot.T
    parts = [(float(body["human_mass_kg"]), human_com, human_inertia)]
    exo_m = float(body["exo_mass_kg"])
    if exo_m > 0.0:
        bar = np.diag([0.0, 1.0, 1.0]) * exo_m * length**2 / 12.0  # uniform bar along x
        parts.append((exo_m, start + axis * 0.5 * length + offset, rot @ bar @ rot.T))
    return _combine(parts)


def _combine(
    parts: list[tuple[float, FloatArray, FloatArray]],
) -> tuple[float, FloatArray, FloatArray]:
    """Total mass, com and inertia about that com (parallel-axis theorem)."""
    mass = float(sum(p[0] for p in parts))
    if mass <= 0.0:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    com = sum((p[0] * p[1] for p in parts), np.zeros(3)) / mass
    inertia = np.zeros((3, 3))
    for m, c, i in parts:
        r = c - com
        inertia += i + m * (float(r @ r) * np.eye(3) - np.outer(r, r))
    return mass, com, inertia


def _sym(m: FloatArray) -> FloatArray:
    out = 0.5 * (m + m.T)
    out[np.abs(out) < 1e-15] = 0.0
    return out


def _mirror_links(
    links: list[DHLink], base: FloatArray, tool: FloatArray
) -> tuple[list[DHLink], FloatArray, FloatArray]:
    """The sagittal mirror image (y → −y) of a modified-D-H leg, same clinical coordinates.

    Conjugating every link transform by M = diag(1, −1, 1) gives Rx(−α)·Tx(a)·Rz(−θ)·Tz(d): a
    revolute joint would turn the other way. Re-orienting each revolute joint frame by Rx(π)
    (F) restores Rz(+θ): for link i, A'' = F^{s(i−1)} · M·A_i·M · F^{s(i)} with s = 1 for
    revolute, which is again a D-H row with α'' = −α + π·(s(i−1) + s(i)), and d'' = −d for
    revolute links. The world-space mirror property is tested (tests/therapy/test_devices).
    """
    out: list[DHLink] = []
    prev = 0
    for link in links:
        s = 0 if link.is_prismatic else 1
        alpha = -link.alpha + math.pi * (prev + s)
        alpha = math.atan2(math.sin(alpha), math.cos(alpha))
        if link.is_prismatic:
            out.append(
                DHLink(
                    a=link.a,
                    alpha=alpha,
                    d=link.d,
                    offset=link.offset,
                    kind="prismatic",
                    theta=-link.theta,
                    qlim=link.qlim,
                    name=link.name,
                )
            )
        else:
            out.append(
                DHLink(
                    a=link.a,
                    alpha=alpha,
                    d=-link.d,
                    offset=link.offset,
                    kind="revolute",
                    qlim=link.qlim,
                    name=link.name,
                )
            )
        prev = s
    base_l = _MIRROR @ base @ _MIRROR
    tool_l = (_FLIP if prev else np.eye(4)) @ _MIRROR @ tool @ _MIRROR
    return out, base_l, tool_l


# --------------------------------------------------------------------------- loading
def list_devices() -> list[str]:
    """Names of the device profiles (the TOML files in this package), sorted."""
    return sorted(p.stem for p in _DIR.glob("*.toml"))


@cache
def _read(name: str) -> Mapping[str, Any]:
    with (_DIR / f"{name}.toml").open("rb") as fh:
        return tomllib.load(fh)


def load_device(name: str) -> DeviceProfile:
    """Read ``therapy/devices/<name>.toml``; ``ValueError`` for an unknown name.

    Each call returns a fresh profile (its mappings may be changed by the caller without
    affecting other users); the file itself is read once per process.
    """
    if not isinstance(name, str) or name not in list_devices():
        raise ValueError(f"unknown device {name!r}; choose one of {', '.join(list_devices())}")
    try:
        return _parse(copy.deepcopy(_read(name)))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"device file {name}.toml is malformed: {exc}") from exc


def _pair_deg(v: Any) -> tuple[float, float]:
    lo, hi = (math.radians(float(x)) for x in v)
    return (lo, hi)


def _length(v: Any) -> float | str:
    return v if isinstance(v, str) else float(v)


def _parse(raw: Mapping[str, Any]) -> DeviceProfile:
    joints: list[JointSpec] = []
    for jr in raw["joints"]:
        kind = jr.get("kind", "revolute")
        dh = jr["dh"]
        if kind == "prismatic":
            mech = (float(jr["mech_limit_m"][0]), float(jr["mech_limit_m"][1]))
            rom = (float(jr["rom_m"][0]), float(jr["rom_m"][1]))
        else:
            mech, rom = _pair_deg(jr["mech_limit_deg"]), _pair_deg(jr["rom_deg"])
        act = jr.get("actuator")
        actuator = (
            ActuatorSpec(
                motor=str(act["motor"]),
                gear_ratio=float(act["gear_ratio"]),
                rated_torque_nm=float(act["rated_torque_nm"]),
                peak_torque_nm=float(act["peak_torque_nm"]),
                max_speed_rad_s=float(act["max_speed_rad_s"]),
                rotor_inertia_kgm2=float(act["rotor_inertia_kgm2"]),
                kind=str(act.get("kind", "electric")),
                note=str(act.get("note", "")),
            )
            if act
            else None
        )
        fr = jr.get("friction")
        friction = (
            FrictionParams(
                breakaway_torque_nm=float(fr["breakaway_torque_nm"]),
                coulomb_torque_nm=float(fr["coulomb_torque_nm"]),
                viscous_nm_s_per_rad=float(fr["viscous_nm_s_per_rad"]),
                breakaway_speed_rad_s=float(fr["breakaway_speed_rad_s"]),
                lugre_sigma0_nm_per_rad=float(fr.get("lugre_sigma0_nm_per_rad", 1.0e4)),
                lugre_sigma1_nm_s_per_rad=float(fr.get("lugre_sigma1_nm_s_per_rad", 30.0)),
            )
            if fr
            else FrictionParams.none()
        )
        seg = jr.get("segments", [])
        joints.append(
            JointSpec(
                name=str(jr["name"]),
                kind=kind,
                mech_limit_rad=mech,
                rom_rad=rom,
                actuated=bool(jr.get("actuated", True)),
                actuator=actuator,
                friction=friction,
                spring_k_nm_per_rad=float(jr.get("spring_k_nm_per_rad", 0.0)),
                spring_rest_rad=math.radians(float(jr.get("spring_rest_deg", 0.0))),
                axis_right=tuple(float(x) for x in jr["axis_right"]),  # type: ignore[arg-type]
                dh=DHRow(
                    a=_length(dh.get("a", 0.0)),
                    alpha_rad=math.radians(float(dh.get("alpha_deg", 0.0))),
                    d=_length(dh.get("d", 0.0)),
                    offset_rad=math.radians(float(dh.get("offset_deg", 0.0))),
                    theta_rad=math.radians(float(dh.get("theta_deg", 0.0))),
                ),
                segments=tuple(str(s) for s in seg),
                coupling=str(jr.get("coupling", "")),
                note=str(jr.get("note", "")),
            )
        )
    base = np.eye(4)
    base[:3, :3] = np.asarray(raw["base"]["rotation"], dtype=float)
    base[:3, 3] = [float(x) for x in raw["base"].get("translation", (0, 0, 0))]
    tool = np.eye(4)
    tool[:3, :3] = np.asarray(raw["tool"]["rotation"], dtype=float)
    base.setflags(write=False)
    tool.setflags(write=False)
    tool_expr = tuple(_length(v) for v in raw["tool"]["translation"])
    features = dict(raw.get("features", {}))
    return DeviceProfile(
        name=str(raw["name"]),
        title=str(raw["title"]),
        paper=str(raw["paper"]),
        reference=str(raw.get("reference", "")),
        joints=tuple(joints),
        actuated_legs=str(raw.get("actuated_legs", "both")),
        convention=str(raw.get("convention", "modified")),
        anthropometrics_method=str(raw.get("anthropometrics", "winter")),
        segment_length_range_m={
            k: (float(v[0]), float(v[1])) for k, v in raw["segment_length_range_m"].items()
        },
        default_segment_lengths_m={
            k: float(v) for k, v in raw["default_segment_lengths_m"].items()
        },
        exo_link_mass_kg={k: float(v) for k, v in raw.get("exo_link_mass_kg", {}).items()},
        reference_patient={k: float(v) for k, v in raw["reference_patient"].items()},
        gains={k: dict(v) for k, v in raw.get("gains", {}).items()},
        base=base,
        tool=tool,
        tool_expr=tool_expr,  # type: ignore[arg-type]
        features=features,
        notes=str(raw.get("notes", "")),
    )
