"""What the simulator needs from a device profile and a patient, gathered in one place.

The leg bodies are built from the profile's own ``DHChain`` (the same links, frames, masses and
inertias that ``therapy.dynamics`` uses), so MuJoCo and therapy's RNEA describe one machine.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from therapy import anthropometrics

Float = NDArray[np.float64]
SIDES: tuple[str, str] = ("left", "right")


@dataclass(frozen=True)
class JointModel:
    """One leg joint as the simulator builds it (leg-level name, no side)."""

    name: str
    kind: str  # "revolute" | "prismatic"
    range: tuple[float, float]  # patient's ROM ∩ mechanical limit (rad or m)
    actuated: bool
    gear_ratio: float
    peak_torque_nm: float  # joint side
    rotor_inertia_kgm2: float  # motor side
    coulomb_nm: float
    viscous_nm_s_per_rad: float
    spring_k_nm_per_rad: float
    spring_rest_rad: float
    coupling: str = ""
    segments: tuple[str, ...] = ()  # body segments the link carries (thigh, shank, foot)

    @property
    def armature_kgm2(self) -> float:
        """Reflected rotor inertia: J_rotor · N²."""
        return self.rotor_inertia_kgm2 * self.gear_ratio**2 if self.actuated else 0.0


@dataclass(frozen=True)
class PatientModel:
    height_m: float
    mass_kg: float
    affected_side: str  # "left" | "right" | "none"
    rom_rad: Mapping[str, tuple[float, float]]
    raw: Mapping[str, Any]


def patient_from(patient: Any) -> PatientModel:
    """Accept a mapping or a dataclass with ``height_m``, ``mass_kg`` (+ optional fields)."""
    if patient is None:
        patient = {"height_m": 1.70, "mass_kg": 70.0}
    raw: dict[str, Any]
    if isinstance(patient, Mapping):
        raw = dict(patient)
    else:
        raw = {k: getattr(patient, k) for k in dir(patient) if not k.startswith("_")}
    for key in ("height_m", "mass_kg"):
        if key not in raw:
            raise ValueError(f"patient.{key} is required")
    h, m = anthropometrics.check_patient_size(float(raw["height_m"]), float(raw["mass_kg"]))
    side = raw.get("affected_side") or "none"
    if side not in ("left", "right", "none"):
        raise ValueError(f"patient.affected_side must be left, right or none, got {side!r}")
    rom = raw.get("rom_rad") or {}
    if not isinstance(rom, Mapping):
        raise ValueError("patient.rom_rad must map joint name → (lo, hi) rad")
    rom_checked: dict[str, tuple[float, float]] = {}
    for k, v in rom.items():
        lo, hi = (float(x) for x in v)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"patient.rom_rad[{k!r}] must be finite (lo, hi) with lo < hi")
        rom_checked[str(k)] = (lo, hi)
    return PatientModel(h, m, side, rom_checked, raw)


def _get(obj: Any, *names: str, default: Any = None) -> Any:
    for n in names:
        if isinstance(obj, Mapping) and n in obj:
            return obj[n]
        if hasattr(obj, n):
            return getattr(obj, n)
    return default


def _friction_of(spec: Any) -> tuple[float, float]:
    """(Coulomb N·m, viscous N·m·s/rad) from the profile's friction parameters."""
    fr = spec.friction  # therapy.friction.FrictionParams
    if fr is None:
        return 0.0, 0.0
    return float(fr.coulomb_torque_nm), float(fr.viscous_nm_s_per_rad)


def joint_models(profile: Any, patient: PatientModel) -> tuple[JointModel, ...]:
    out = []
    rom = profile.rom_rad(patient.raw)  # the patient's ROM clipped to the mechanical limits
    for spec in profile.joints:
        name = str(spec.name)
        lo, hi = (float(v) for v in rom[name])
        if lo >= hi:
            raise ValueError(f"{name}: the patient's range of motion is empty ({lo:g}..{hi:g})")
        act = spec.actuator
        actuated = bool(spec.actuated) and act is not None
        gear = float(act.gear_ratio) if act is not None and actuated else 1.0
        peak = float(act.peak_torque_nm) if act is not None and actuated else 0.0
        rotor = float(act.rotor_inertia_kgm2) if act is not None and actuated else 0.0
        coulomb, viscous = _friction_of(spec)
        out.append(
            JointModel(
                name=name,
                kind=str(_get(spec, "kind", default="revolute")),
                range=(lo, hi),
                actuated=actuated,
                gear_ratio=gear,
                peak_torque_nm=peak,
                rotor_inertia_kgm2=rotor,
                coulomb_nm=coulomb,
                viscous_nm_s_per_rad=viscous,
                spring_k_nm_per_rad=float(_get(spec, "spring_k_nm_per_rad", default=0.0) or 0.0),
                spring_rest_rad=float(_get(spec, "spring_rest_rad", default=0.0) or 0.0),
                coupling=str(_get(spec, "coupling", default="") or ""),
                segments=tuple(_get(spec, "segments", default=()) or ()),
            )
        )
    return tuple(out)


def joint_frames_at_zero(chain: Any) -> tuple[Float, Float, Float]:
    """Per joint: local pose (parent joint frame → joint frame at q=0, the chain's base folded
    into the first), and the world pose at q=0; plus the link-frame factor B (joint → link).

    Uses only ``DHLink.factors`` (``T_i(q) = A·J(q)·B``), so standard and modified D-H share
    one path, as in ``therapy.kinematics``.
    """
    n = chain.n
    local = np.empty((n, 4, 4))
    world = np.empty((n, 4, 4))
    bs = np.empty((n, 4, 4))
    prev_b = np.asarray(chain.base, dtype=float)
    cur = np.eye(4)
    for i, link in enumerate(chain.links):
        a, b = link.factors(chain.convention)
        local[i] = prev_b @ a
        cur = cur @ local[i]
        world[i] = cur
        bs[i] = b
        prev_b = b
    return local, world, bs


def link_inertial(link: Any, b: Float) -> tuple[float, Float, Float]:
    """Mass, com (joint frame) and inertia about the com (joint-frame axes)."""
    r, p = b[:3, :3], b[:3, 3]
    com = r @ np.asarray(link.com, dtype=float) + p
    inertia = r @ np.asarray(link.inertia, dtype=float) @ r.T
    return float(link.mass), com, inertia


def tool_pose_at_zero(chain: Any) -> Float:
    """World pose (chain frame) of the chain's tool at q=0."""
    return np.asarray(chain.fk(np.zeros(chain.n)), dtype=float)
