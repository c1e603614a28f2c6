"""Closed-form Lagrange models of the papers' legs, derived afresh (the papers carry typos).

Each model returns ``LagrangeTerms(M, C, g)`` with τ = M q̈ + C q̇ + g; C comes from the
Christoffel symbols of the analytic ∂M/∂q, so Ṁ − 2C is skew-symmetric. They are written
independently of the D-H machinery and serve as its reference (tests: RNEA equals them).

Models
- ``planar_2link_terms``: hip–knee leg of papers 003/004 in a vertical plane.
- ``planar_3link_terms``: hip–knee–ankle leg (papers 000/001 sagittal part).
  Planar angles are measured from the +x axis, counter-clockwise, gravity along −y; the leg
  hanging straight down is q1 = −π/2. Segment com distances are from the proximal joint
  along the segment; inertias are about the com, normal to the plane.
- ``paper000_leg_torque``: paper 000's point-mass leg (2-25)–(2-27) in its own variables
  (angles from the downward vertical), with its typos fixed: the inertial terms multiply
  θ̈ (printed θ̇), and (2-25)'s θ̇1θ̇2 bracket loses the stray "+ θ3" term.
- ``leg4dof_terms``: paper 001's leg, modified D-H Table I — hip internal/external rotation
  about the vertical z0, then hip, knee and ankle flexion about parallel horizontal axes.
  Its printed kinetic energy (17) and torques (19)–(21) have wrong factors (e.g. 2θ̇1+2θ̇2+θ̇3,
  4 m3 lc2²) and miss the hip-rotation terms; here M, C, g are derived from
  KE = ½ Σ m (ṙ² + ż² + r² ψ̇²) + ½ Σ ωᵀ I ω with the segment plane turning at ψ̇ = θ̇1.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

Float = NDArray[np.float64]


@dataclass(frozen=True)
class LagrangeTerms:
    """τ = M q̈ + C q̇ + g at the state (q, qd) the terms were built for."""

    M: Float
    C: Float
    g: Float
    qd: Float

    def torque(self, qdd: ArrayLike) -> Float:
        """Joint torques (N·m) for the accelerations ``qdd`` (rad/s²)."""
        return self.M @ np.asarray(qdd, dtype=float) + self.C @ self.qd + self.g


def _terms(m: Float, dm: Float, g: Float, qd: Float) -> LagrangeTerms:
    """C_kj = Σ_i ½ (∂_i M_kj + ∂_j M_ki − ∂_k M_ij) q̇_i from dm[i] = ∂M/∂q_i."""
    gamma = 0.5 * (dm + dm.transpose(2, 1, 0) - dm.transpose(1, 0, 2))  # [i, k, j]
    return LagrangeTerms(m, np.einsum("ikj,i->kj", gamma, qd), g, qd)


@dataclass(frozen=True)
class Segment:
    """One rigid segment: mass (kg), length (m), com from the proximal joint (m), inertia.

    ``inertia_kgm2`` is about the com: a number (the moment about the joint axis, planar
    models), or ``(Ixx, Iyy, Izz)`` / a diagonal 3×3 in the segment's D-H frame (x along the
    segment, z along the flexion axis), as ``leg4dof_terms`` needs. Any object with these
    four attributes works, e.g. ``therapy.anthropometrics.Segment``.
    """

    mass_kg: float
    length_m: float
    com_m: float
    inertia_kgm2: float | tuple[float, float, float] | Float = 0.0

    def _principal(self) -> tuple[float, float, float]:
        i = np.asarray(self.inertia_kgm2, dtype=float)
        if i.ndim == 0:
            return 0.0, 0.0, float(i)
        if i.shape == (3,):
            return float(i[0]), float(i[1]), float(i[2])
        if i.shape == (3, 3):
            if np.abs(i - np.diag(np.diag(i))).max() > 1e-12 * max(1.0, np.abs(i).max()):
                raise ValueError("inertia_kgm2 must be diagonal in the segment's D-H frame")
            return float(i[0, 0]), float(i[1, 1]), float(i[2, 2])
        raise ValueError("inertia_kgm2 must be a number, 3 principal moments or a 3×3 matrix")

    @property
    def izz(self) -> float:
        return self._principal()[2]

    @property
    def ixx_iyy(self) -> tuple[float, float]:
        ixx, iyy, _ = self._principal()
        return ixx, iyy


def _vec(name: str, value: ArrayLike, n: int) -> Float:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be {n} finite numbers, got shape {arr.shape}")
    return arr


class SegmentLike(Protocol):
    """Anything with a segment's four fields (``Segment``, ``therapy.anthropometrics.Segment``)."""

    @property
    def mass_kg(self) -> float: ...
    @property
    def length_m(self) -> float: ...
    @property
    def com_m(self) -> float: ...
    @property
    def inertia_kgm2(self) -> Any: ...


def _segments(segments: Sequence[SegmentLike], n: int) -> list[Segment]:
    if len(segments) != n:
        raise ValueError(f"segments must hold {n} segments, got {len(segments)}")
    out = []
    for s in segments:
        seg = (
            s if isinstance(s, Segment) else Segment(s.mass_kg, s.length_m, s.com_m, s.inertia_kgm2)
        )
        seg._principal()  # validates the inertia now, with a clear message
        out.append(seg)
    return out


def planar_2link_terms(
    segments: Sequence[SegmentLike], q: ArrayLike, qd: ArrayLike, g_m_s2: float = 9.81
) -> LagrangeTerms:
    """Hip–knee planar leg (papers 003/004). q = (hip, knee) from +x, gravity −y."""
    s1, s2 = _segments(segments, 2)
    q1, q2 = _vec("q", q, 2)
    qd_a = _vec("qd", qd, 2)
    m1, lc1, i1 = s1.mass_kg, s1.com_m, s1.izz
    m2, l1, lc2, i2 = s2.mass_kg, s1.length_m, s2.com_m, s2.izz
    c2, sn2 = math.cos(q2), math.sin(q2)
    m = np.array(
        [
            [
                m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + i1 + i2,
                m2 * (lc2**2 + l1 * lc2 * c2) + i2,
            ],
            [m2 * (lc2**2 + l1 * lc2 * c2) + i2, m2 * lc2**2 + i2],
        ]
    )
    dm = np.zeros((2, 2, 2))
    dm[1] = [[-2 * m2 * l1 * lc2 * sn2, -m2 * l1 * lc2 * sn2], [-m2 * l1 * lc2 * sn2, 0.0]]
    c1, c12 = math.cos(q1), math.cos(q1 + q2)
    g = g_m_s2 * np.array([(m1 * lc1 + m2 * l1) * c1 + m2 * lc2 * c12, m2 * lc2 * c12])
    return _terms(m, dm, g, qd_a)


def planar_3link_terms(
    segments: Sequence[SegmentLike], q: ArrayLike, qd: ArrayLike, g_m_s2: float = 9.81
) -> LagrangeTerms:
    """Hip–knee–ankle planar leg. q = (hip, knee, ankle) from +x, gravity −y."""
    sa, sb, sc = _segments(segments, 3)
    q1, q2, q3 = _vec("q", q, 3)
    qd_a = _vec("qd", qd, 3)
    m1, m2, m3 = sa.mass_kg, sb.mass_kg, sc.mass_kg
    l1, l2 = sa.length_m, sb.length_m
    lc1, lc2, lc3 = sa.com_m, sb.com_m, sc.com_m
    i1, i2, i3 = sa.izz, sb.izz, sc.izz
    c2, c3, c23 = math.cos(q2), math.cos(q3), math.cos(q2 + q3)
    m11 = (
        i1
        + i2
        + i3
        + m1 * lc1**2
        + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2)
        + m3 * (l1**2 + l2**2 + lc3**2 + 2 * l1 * l2 * c2 + 2 * l1 * lc3 * c23 + 2 * l2 * lc3 * c3)
    )
    m12 = (
        i2
        + i3
        + m2 * (lc2**2 + l1 * lc2 * c2)
        + m3 * (l2**2 + lc3**2 + l1 * l2 * c2 + l1 * lc3 * c23 + 2 * l2 * lc3 * c3)
    )
    m13 = i3 + m3 * (lc3**2 + l1 * lc3 * c23 + l2 * lc3 * c3)
    m22 = i2 + i3 + m2 * lc2**2 + m3 * (l2**2 + lc3**2 + 2 * l2 * lc3 * c3)
    m23 = i3 + m3 * (lc3**2 + l2 * lc3 * c3)
    m33 = i3 + m3 * lc3**2
    m = np.array([[m11, m12, m13], [m12, m22, m23], [m13, m23, m33]])
    dm = _planar3_dm([sa, sb, sc], np.array([q1, q2, q3]))
    c1, c12, c123 = math.cos(q1), math.cos(q1 + q2), math.cos(q1 + q2 + q3)
    g = g_m_s2 * np.array(
        [
            (m1 * lc1 + (m2 + m3) * l1) * c1 + (m2 * lc2 + m3 * l2) * c12 + m3 * lc3 * c123,
            (m2 * lc2 + m3 * l2) * c12 + m3 * lc3 * c123,
            m3 * lc3 * c123,
        ]
    )
    return _terms(m, dm, g, qd_a)


def paper000_leg_torque(
    theta: ArrayLike,
    thetad: ArrayLike,
    thetadd: ArrayLike,
    masses_kg: ArrayLike,
    lengths_m: ArrayLike,
    g_m_s2: float = 9.81,
) -> Float:
    """Paper 000's (2-25)–(2-27), corrected: point masses m_i at the ends of links d_i.

    Angles from the downward vertical (θ = 0 hanging), relative between links.
    """
    t1, t2, t3 = _vec("theta", theta, 3)
    w1, w2, w3 = _vec("thetad", thetad, 3)
    a1, a2, a3 = _vec("thetadd", thetadd, 3)
    m1, m2, m3 = _vec("masses_kg", masses_kg, 3)
    d1, d2, d3 = _vec("lengths_m", lengths_m, 3)
    g = g_m_s2
    c2, c3, c23 = math.cos(t2), math.cos(t3), math.cos(t2 + t3)
    s2, s3, s23 = math.sin(t2), math.sin(t3), math.sin(t2 + t3)
    s1, s12, s123 = math.sin(t1), math.sin(t1 + t2), math.sin(t1 + t2 + t3)
    m23, m123 = m2 + m3, m1 + m2 + m3
    tau1 = (
        (
            m123 * d1**2
            + m23 * d2**2
            + m3 * d3**2
            + 2 * m23 * d1 * d2 * c2
            + 2 * m3 * d1 * d3 * c23
            + 2 * m3 * d2 * d3 * c3
        )
        * a1
        + (
            m23 * d2**2
            + m3 * d3**2
            + m23 * d1 * d2 * c2
            + m3 * d1 * d3 * c23
            + 2 * m3 * d2 * d3 * c3
        )
        * a2
        + (m3 * d3**2 + m3 * d1 * d3 * c23 + m3 * d2 * d3 * c3) * a3
        - 2 * (m23 * d1 * d2 * s2 + m3 * d1 * d3 * s23) * w1 * w2
        - 2 * (m3 * d1 * d3 * s23 + m3 * d2 * d3 * s3) * w2 * w3
        - 2 * (m3 * d1 * d3 * s23 + m3 * d2 * d3 * s3) * w1 * w3
        - (m23 * d1 * d2 * s2 + m3 * d1 * d3 * s23) * w2**2
        - (m3 * d1 * d3 * s23 + m3 * d2 * d3 * s3) * w3**2
        + m123 * g * d1 * s1
        + m23 * g * d2 * s12
        + m3 * g * d3 * s123
    )
    tau2 = (
        (m23 * d2**2 + m3 * d3**2 + m23 * d1 * d2 * c2 + m3 * d1 * d3 * c23 + 2 * m3 * d2 * d3 * c3)
        * a1
        + (m23 * d2**2 + m3 * d3**2 + 2 * m3 * d2 * d3 * c3) * a2
        + (m3 * d3**2 + m3 * d2 * d3 * c3) * a3
        - 2 * m3 * d2 * d3 * s3 * w1 * w3
        - 2 * m3 * d2 * d3 * s3 * w2 * w3
        + (m23 * d1 * d2 * s2 + m3 * d1 * d3 * s23) * w1**2
        - m3 * d2 * d3 * s3 * w3**2
        + m23 * g * d2 * s12
        + m3 * g * d3 * s123
    )
    tau3 = (
        (m3 * d3**2 + m3 * d1 * d3 * c23 + m3 * d2 * d3 * c3) * a1
        + (m3 * d3**2 + m3 * d2 * d3 * c3) * a2
        + m3 * d3**2 * a3
        + 2 * m3 * d2 * d3 * s3 * w1 * w2
        + (m3 * d1 * d3 * s23 + m3 * d2 * d3 * s3) * w1**2
        + m3 * d2 * d3 * s3 * w2**2
        + m3 * g * d3 * s123
    )
    return np.array([tau1, tau2, tau3])


def leg4dof_terms(
    segments: Sequence[SegmentLike],
    q: ArrayLike,
    qd: ArrayLike,
    g_m_s2: float = 9.81,
    hip_rotation_inertia_kgm2: float = 0.0,
) -> LagrangeTerms:
    """Paper 001's leg: q = (hip rotation, hip flexion, knee, ankle), Table I (modified D-H).

    ``segments`` = thigh, shank, foot; each com lies on its segment's D-H x axis at
    ``com_m`` from the proximal joint, with principal inertias (Ixx, Iyy, Izz) in that frame.
    z0 is vertical (gravity −z0); flexion angles put the segment at −(θ2+…) below the
    horizontal in the plane that hip rotation turns (the leg hangs at θ2 = +π/2).
    ``hip_rotation_inertia_kgm2`` is the rotating hip part's moment about z0.
    """
    segs = _segments(segments, 3)
    qa = _vec("q", q, 4)
    qd_a = _vec("qd", qd, 4)
    phi = np.cumsum(qa[1:])  # absolute segment angles in the plane
    cphi, sphi = np.cos(phi), np.sin(phi)
    lengths = [s.length_m for s in segs]
    # in-plane com coordinates: r (horizontal, along the plane) and −z; and ∂r/∂θ_j (j = 2..4)
    r = np.zeros(3)
    dr = np.zeros((3, 3))  # dr[k, j] = ∂r_k / ∂θ_{j+2}
    for k, seg in enumerate(segs):
        terms = [(lengths[i], i) for i in range(k)] + [(seg.com_m, k)]
        for length, i in terms:
            r[k] += length * cphi[i]
            dr[k, : i + 1] -= length * sphi[i]
    m = np.zeros((4, 4))
    dm = np.zeros((4, 4, 4))
    m11 = hip_rotation_inertia_kgm2
    for k, seg in enumerate(segs):
        ixx, iyy = seg.ixx_iyy
        m11 += seg.mass_kg * r[k] ** 2 + ixx * sphi[k] ** 2 + iyy * cphi[k] ** 2
        for j in range(k + 1):  # φ_k contains θ_{j+2} for j <= k
            dm[j + 1, 0, 0] += 2 * seg.mass_kg * r[k] * dr[k, j]
            dm[j + 1, 0, 0] += 2 * (ixx - iyy) * sphi[k] * cphi[k]
    m[0, 0] = m11
    planar_segs = [Segment(s.mass_kg, s.length_m, s.com_m, s.izz) for s in segs]
    # the flexion block is the planar 3-link leg (KE does not care about the angle's sign)
    planar = planar_3link_terms(planar_segs, qa[1:], qd_a[1:], 0.0)
    m[1:, 1:] = planar.M
    dm[1:, 1:, 1:] = _planar3_dm(planar_segs, qa[1:])
    # potential: U = g Σ m_k z_k, z_k = −(Σ l_i sin φ_i + lc_k sin φ_k)
    g = np.zeros(4)
    for k, seg in enumerate(segs):
        terms = [(lengths[i], i) for i in range(k)] + [(seg.com_m, k)]
        for length, i in terms:
            g[1 : i + 2] -= g_m_s2 * seg.mass_kg * length * cphi[i]
    return _terms(m, dm, g, qd_a)


def _planar3_dm(segments: Sequence[Segment], q: Float) -> Float:
    """∂M/∂q_i of ``planar_3link_terms`` as dm[i] (M depends on q2 and q3 only)."""
    _, sb, sc = segments
    l1, l2 = segments[0].length_m, sb.length_m
    m2, m3, lc2, lc3 = sb.mass_kg, sc.mass_kg, sb.com_m, sc.com_m
    s2, s3, s23 = math.sin(q[1]), math.sin(q[2]), math.sin(q[1] + q[2])
    a, b, d = (m2 * lc2 + m3 * l2) * l1, m3 * l1 * lc3, m3 * l2 * lc3
    dm = np.zeros((3, 3, 3))
    x12 = -a * s2 - b * s23
    dm[1] = [[2 * x12, x12, -b * s23], [x12, 0, 0], [-b * s23, 0, 0]]
    dm[2] = [
        [-2 * b * s23 - 2 * d * s3, -b * s23 - 2 * d * s3, -b * s23 - d * s3],
        [-b * s23 - 2 * d * s3, -2 * d * s3, -d * s3],
        [-b * s23 - d * s3, -d * s3, 0],
    ]
    return dm
