"""Body-segment parameters of the leg (thigh, shank, foot) from a patient's height and mass.

``segment_parameters(height_m, mass_kg, method)`` returns ``{"thigh", "shank", "foot"}`` →
:class:`Segment` (mass, length, centre of mass from the proximal joint, 3×3 inertia about the
centre of mass). Methods:

``"thesis"`` — paper 002, eqs. (2)–(22), in its own units (H in inches, W in lb):
    body specific gravity B = 0.6905 + 0.0297·H/W^(1/3); body volume W/B; segment volume =
    (0.0922, 0.0464, 0.0124) × body volume; segment mass = volume × segment specific gravity;
    lengths (0.245, 0.285, 0.152)·H, ankle-to-sole 0.043·H; centre of mass (0.41, 0.393, 0.445)
    × length; principal inertias m·(k·L)² with radii of gyration k thigh (0.124, 0.267, 0.267),
    shank (0.281, 0.114, 0.275), foot (0.124, 0.245, 0.257). Units cancel, so a segment's mass
    is ``mass_kg × volume fraction × segment s.g. / B``.

    **Thigh choice.** Eq. (3) lost its operator ("1.035 ? 0.814·B"); Table 7's thigh (5.65 kg
    for 73.95 kg, 170.18 cm) implies a thigh specific gravity of ≈0.874 — lighter than water,
    impossible for lean tissue and bone (shank and foot use 1.065 and 1.071). We take the
    equation's constant, **1.035 g/cm³**, which gives 6.69 kg (9.0 % of body mass, against
    Winter's 10.0 %); pass ``thigh_density_g_cm3=0.874`` to reproduce Table 7's 5.65 kg.
    Shank 3.465 kg and foot 0.931 kg reproduce Table 7's 3.48 / 0.93 kg (to 0.5 %).

    **Table 7's printed lengths** (41 cm, 48.79 cm) differ from eqs. (13)–(14) (41.69, 48.50 cm)
    by 1.7 % and 0.6 %; its inertias (0.0151, 0.070 …) were computed from the equations' lengths,
    which we keep. The thesis's "shank length" 0.285·H is the knee height above the floor
    (it includes the 0.043·H ankle height); profiles that need a knee-to-ankle length for a
    standing leg use the ``"winter"`` method instead (documented per profile).

``"baluch"`` — paper 001's percentages. The paper labels m₁ (22.36 %) "shank" and m₂ (8.78 %)
    "thigh", but its link 1 is the thigh (its Fig. 1 and text: "l₁, l₂ and l₃ represent lengths
    of thigh, calf and feet"). We resolve by index: thigh = (22.36 % mass, 26 % height, com
    43.3 %), shank = (8.78 %, 24 %, 43.3 %), foot = (3.66 %, 12 %, 42.9 %). The thigh share is
    far above standard tables (≈10 %); kept as published, for comparison. The paper gives no
    inertias: we use Winter's radii of gyration (transverse) and de Leva's (longitudinal).

``"winter"`` — Winter, *Biomechanics and Motor Control of Human Movement* (4th ed., 2009),
    Table 4.1 (Dempster's data): mass fractions 0.100 / 0.0465 / 0.0145, com 0.433 / 0.433 /
    0.50 from the proximal end, radius of gyration about the com 0.323 / 0.302 / 0.475; segment
    lengths from Drillis & Contini's stature fractions (thigh 0.245·H, shank 0.246·H, foot
    0.152·H, ankle height 0.039·H). Winter gives no longitudinal radius: de Leva's is used.

``"de_leva"`` — de Leva (1996), J. Biomech. 29(9):1223–1230, male table: mass 14.16 / 4.33 /
    1.37 %, com 40.95 / 44.59 / 44.15 %, radii (sagittal, transverse, longitudinal) thigh
    (32.9, 32.9, 14.9), shank (25.5, 24.9, 10.3), foot (25.7, 24.5, 12.4) % of segment length;
    lengths scaled from the 1741 mm reference stature (422.2 / 434.0 / 258.1 mm).

Segment frame (for ``inertia_kgm2``): x along the segment's long axis (proximal → distal; for
the foot, heel → toe), y medio-lateral (the flexion axis), z = x × y. ``com_m`` is measured
along x from the proximal joint for the thigh (hip) and shank (knee); for the foot it is
measured from the heel, as the sources measure the foot's length (heel to toe; Winter's 0.50
is applied to that length too). The ankle sits :data:`ANKLE_FROM_HEEL_FRAC` of the foot length
ahead of the heel, so the foot's com lies ``com_m − 0.23·length`` ahead of the ankle.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

SEGMENT_NAMES: tuple[str, str, str] = ("thigh", "shank", "foot")
METHODS: tuple[str, ...] = ("thesis", "baluch", "winter", "de_leva")

HEIGHT_RANGE_M: tuple[float, float] = (0.5, 2.5)
MASS_RANGE_KG: tuple[float, float] = (10.0, 300.0)

_M_PER_IN = 0.0254
_KG_PER_LB = 0.45359237

#: Where the ankle joint sits along the foot, from the heel, as a fraction of foot length.
ANKLE_FROM_HEEL_FRAC = 0.23

#: Thigh specific gravity (g/cm³) used by the thesis method; see the module docstring.
THESIS_THIGH_DENSITY_G_CM3 = 1.035
#: Thigh specific gravity implied by the thesis's Table 7 (5.65 kg); implausible, < water.
TABLE7_THIGH_DENSITY_G_CM3 = 0.874


@dataclass(frozen=True, eq=False)
class Segment:
    """One body segment. ``inertia_kgm2`` is about the com, in the segment frame."""

    mass_kg: float
    length_m: float
    com_m: float
    inertia_kgm2: FloatArray = field(repr=False)

    def __post_init__(self) -> None:
        inertia = np.array(self.inertia_kgm2, dtype=np.float64).reshape(3, 3)
        inertia.setflags(write=False)
        object.__setattr__(self, "inertia_kgm2", inertia)


@dataclass(frozen=True)
class _Table:
    mass_frac: tuple[float, float, float]  # of body mass (used unless density-based)
    length_frac: tuple[float, float, float]  # of stature
    com_frac: tuple[float, float, float]  # of segment length, from the proximal joint
    # radii of gyration per segment as (longitudinal, medio-lateral, third), fraction of length
    radii: tuple[tuple[float, float, float], ...]
    ankle_height_frac: float


# Winter (2009) Table 4.1 transverse radii; longitudinal from de Leva (1996).
_WINTER = _Table(
    mass_frac=(0.100, 0.0465, 0.0145),
    length_frac=(0.245, 0.246, 0.152),
    com_frac=(0.433, 0.433, 0.50),
    radii=((0.149, 0.323, 0.323), (0.103, 0.302, 0.302), (0.124, 0.475, 0.475)),
    ankle_height_frac=0.039,
)
_DE_LEVA = _Table(
    mass_frac=(0.1416, 0.0433, 0.0137),
    length_frac=(422.2 / 1741.0, 434.0 / 1741.0, 258.1 / 1741.0),
    com_frac=(0.4095, 0.4459, 0.4415),
    radii=((0.149, 0.329, 0.329), (0.103, 0.255, 0.249), (0.124, 0.257, 0.245)),
    ankle_height_frac=0.039,
)
_BALUCH = _Table(
    mass_frac=(0.2236, 0.0878, 0.0366),  # label mix-up resolved by index, see docstring
    length_frac=(0.26, 0.24, 0.12),
    com_frac=(0.433, 0.433, 0.429),
    radii=_WINTER.radii,
    ankle_height_frac=0.039,
)
# Thesis: radii of gyration as printed, reordered to (longitudinal, medio-lateral, third):
# thigh (0.124, 0.267, 0.267) and foot (0.124, 0.245, 0.257) list the longitudinal first; the
# shank (0.281, 0.114, 0.275) lists it second.
_THESIS = _Table(
    mass_frac=(0.0922, 0.0464, 0.0124),  # segment VOLUME fractions of body volume
    length_frac=(0.245, 0.285, 0.152),
    com_frac=(0.41, 0.393, 0.445),
    radii=((0.124, 0.267, 0.267), (0.114, 0.281, 0.275), (0.124, 0.245, 0.257)),
    ankle_height_frac=0.043,
)
_TABLES: dict[str, _Table] = {
    "thesis": _THESIS,
    "baluch": _BALUCH,
    "winter": _WINTER,
    "de_leva": _DE_LEVA,
}
_THESIS_SHANK_FOOT_DENSITY_G_CM3 = (1.065, 1.071)


def _check_range(name: str, value: float, lo: float, hi: float, unit: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(x) or not lo <= x <= hi:
        raise ValueError(f"{name} must be between {lo:g} and {hi:g} {unit}, got {value!r}")
    return x


def check_patient_size(height_m: float, mass_kg: float) -> tuple[float, float]:
    """Validate height and mass; raise ``ValueError`` naming the bad field."""
    h = _check_range("height_m", height_m, *HEIGHT_RANGE_M, "m")
    m = _check_range("mass_kg", mass_kg, *MASS_RANGE_KG, "kg")
    return h, m


def thesis_body_specific_gravity(height_m: float, mass_kg: float) -> float:
    """Paper 002 eq. (2): B = 0.6905 + 0.0297·H/W^(1/3), H in inches, W in lb."""
    h, m = check_patient_size(height_m, mass_kg)
    ponderal_index = (h / _M_PER_IN) / (m / _KG_PER_LB) ** (1.0 / 3.0)
    return 0.6905 + 0.0297 * ponderal_index


def _table(method: str) -> _Table:
    try:
        return _TABLES[method]
    except KeyError:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}") from None


def segment_parameters(
    height_m: float,
    mass_kg: float,
    method: str = "thesis",
    *,
    thigh_density_g_cm3: float | None = None,
) -> dict[str, Segment]:
    """Thigh, shank and foot parameters of one leg.

    ``thigh_density_g_cm3`` (thesis method only) overrides the thigh specific gravity; the
    default is :data:`THESIS_THIGH_DENSITY_G_CM3` (see the module docstring).
    """
    h, m = check_patient_size(height_m, mass_kg)
    table = _table(method)
    if thigh_density_g_cm3 is not None and method != "thesis":
        raise ValueError("thigh_density_g_cm3 applies to method 'thesis' only")
    if method == "thesis":
        rho_thigh = (
            THESIS_THIGH_DENSITY_G_CM3
            if thigh_density_g_cm3 is None
            else _check_range("thigh_density_g_cm3", thigh_density_g_cm3, 0.5, 2.0, "g/cm³")
        )
        b = thesis_body_specific_gravity(h, m)
        densities = (rho_thigh, *_THESIS_SHANK_FOOT_DENSITY_G_CM3)
        masses = [m * vf * rho / b for vf, rho in zip(table.mass_frac, densities, strict=True)]
    else:
        masses = [m * f for f in table.mass_frac]
    out: dict[str, Segment] = {}
    for i, name in enumerate(SEGMENT_NAMES):
        length = table.length_frac[i] * h
        k = np.asarray(table.radii[i]) * length
        out[name] = Segment(
            mass_kg=masses[i],
            length_m=length,
            com_m=table.com_frac[i] * length,
            inertia_kgm2=np.diag(masses[i] * k**2),
        )
    return out


def ankle_height_m(height_m: float, method: str = "thesis") -> float:
    """Height of the ankle joint above the sole (thesis eq. (16): 0.043·H)."""
    h = _check_range("height_m", height_m, *HEIGHT_RANGE_M, "m")
    return _table(method).ankle_height_frac * h


def body_mass_split_kg(
    height_m: float, mass_kg: float, method: str = "thesis"
) -> Mapping[str, float]:
    """Where the body mass sits: ``leg_kg`` (one leg) and ``upper_body_kg`` (pelvis, trunk,
    arms, head — everything the two legs do not carry), for the simulator's pelvis body."""
    segs = segment_parameters(height_m, mass_kg, method)
    leg = sum(s.mass_kg for s in segs.values())
    upper = mass_kg - 2.0 * leg
    if upper <= 0.0:
        raise ValueError(f"method {method!r} puts all of mass_kg={mass_kg:g} in the legs")
    return {"leg_kg": leg, "upper_body_kg": upper}
