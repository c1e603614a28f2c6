"""RNEA against the closed-form Lagrange models of papers 000, 001, 003/004; 001's energy checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from therapy.anthropometrics import segment_parameters
from therapy.dynamics.lagrange import (
    LagrangeTerms,
    Segment,
    leg4dof_terms,
    paper000_leg_torque,
    planar_2link_terms,
    planar_3link_terms,
)
from therapy.kinematics import DHChain, DHLink, rot_z, trans

G = 9.81
seeds = st.integers(0, 2**32 - 1)


def random_segments(rng: np.random.Generator, n: int) -> list[Segment]:
    out = []
    for _ in range(n):
        length = float(rng.uniform(0.1, 0.6))
        mass = float(rng.uniform(0.5, 10.0))
        inertia = tuple(float(x) for x in rng.uniform(0.001, 0.2, 3))
        out.append(Segment(mass, length, float(rng.uniform(0.0, length)), inertia))  # type: ignore[arg-type]
    return out


def planar_chain(segments: list[Segment]) -> DHChain:
    """Standard D-H chain in the x–y plane: frame i sits at the distal end of segment i."""
    links = [
        DHLink(
            a=s.length_m,
            alpha=0.0,
            d=0.0,
            mass=s.mass_kg,
            com=(s.com_m - s.length_m, 0.0, 0.0),
            inertia=np.diag(np.asarray(s.inertia_kgm2, dtype=float)),
        )
        for s in segments
    ]
    return DHChain(links, "standard", gravity=(0.0, -G, 0.0))


def leg4dof_chain(segments: list[Segment], hip_rot_izz: float) -> DHChain:
    """Paper 001's Table I (modified D-H); segment frames at the proximal joints."""
    thigh, shank, foot = segments
    inertias = [np.diag(np.asarray(s.inertia_kgm2, dtype=float)) for s in segments]
    links = [
        DHLink(0.0, 0.0, 0.0, mass=1.3, inertia=np.diag([0.004, 0.005, hip_rot_izz])),
        DHLink(
            0.0, -math.pi / 2, 0.0, mass=thigh.mass_kg, com=(thigh.com_m, 0, 0), inertia=inertias[0]
        ),
        DHLink(
            thigh.length_m,
            0.0,
            0.0,
            mass=shank.mass_kg,
            com=(shank.com_m, 0, 0),
            inertia=inertias[1],
        ),
        DHLink(
            shank.length_m, 0.0, 0.0, mass=foot.mass_kg, com=(foot.com_m, 0, 0), inertia=inertias[2]
        ),
    ]
    return DHChain(links, "modified", tool=trans(x_m=foot.length_m))


def state(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return rng.uniform(-math.pi, math.pi, n), rng.uniform(-4, 4, n), rng.uniform(-20, 20, n)


def assert_terms_match(
    chain: DHChain, terms: LagrangeTerms, q: np.ndarray, qdd: np.ndarray
) -> None:
    tau = chain.inverse_dynamics(q, terms.qd, qdd)
    scale = max(1.0, float(np.abs(tau).max()))
    np.testing.assert_allclose(terms.torque(qdd), tau, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(
        terms.M, chain.mass_matrix(q), rtol=0, atol=1e-9 * np.abs(terms.M).max()
    )
    np.testing.assert_allclose(terms.g, chain.gravity_torque(q), rtol=0, atol=1e-9 * scale)
    # C itself, not only C·q̇: both are Christoffel matrices, so they must coincide
    c_rnea = chain.coriolis_matrix(q, terms.qd)
    np.testing.assert_allclose(terms.C, c_rnea, rtol=0, atol=1e-9 * max(1.0, np.abs(c_rnea).max()))


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_planar_2link_lagrange_equals_rnea(seed: int) -> None:
    rng = np.random.default_rng(seed)
    segs = random_segments(rng, 2)
    q, qd, qdd = state(rng, 2)
    assert_terms_match(planar_chain(segs), planar_2link_terms(segs, q, qd, G), q, qdd)


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_planar_3link_lagrange_equals_rnea(seed: int) -> None:
    rng = np.random.default_rng(seed)
    segs = random_segments(rng, 3)
    q, qd, qdd = state(rng, 3)
    assert_terms_match(planar_chain(segs), planar_3link_terms(segs, q, qd, G), q, qdd)


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_paper000_corrected_point_mass_leg_equals_rnea(seed: int) -> None:
    rng = np.random.default_rng(seed)
    masses, lengths = rng.uniform(0.5, 10, 3), rng.uniform(0.1, 0.6, 3)
    theta, thetad, thetadd = state(rng, 3)
    # angles from the downward vertical: frame 0's x axis points down
    links = [
        DHLink(a=float(d), alpha=0.0, d=0.0, mass=float(m))
        for m, d in zip(masses, lengths, strict=True)
    ]
    chain = DHChain(links, gravity=(0.0, -G, 0.0), base=rot_z(-math.pi / 2))
    tau = chain.inverse_dynamics(theta, thetad, thetadd)
    got = paper000_leg_torque(theta, thetad, thetadd, masses, lengths, G)
    np.testing.assert_allclose(got, tau, rtol=0, atol=1e-9 * max(1.0, np.abs(tau).max()))


def test_paper000_printed_typo_would_be_caught() -> None:
    """The '+ θ3' inside (2-25)'s θ̇1θ̇2 bracket is a typo: adding it breaks the agreement."""
    masses, lengths = np.array([5.0, 3.0, 1.0]), np.array([0.41, 0.39, 0.1])
    theta, thetad, thetadd = np.array([0.3, -0.4, 0.2]), np.array([1.0, 2.0, -1.0]), np.zeros(3)
    good = paper000_leg_torque(theta, thetad, thetadd, masses, lengths, G)
    typo = good[0] - 2 * theta[2] * thetad[0] * thetad[1]
    links = [
        DHLink(a=float(d), alpha=0.0, d=0.0, mass=float(m))
        for m, d in zip(masses, lengths, strict=True)
    ]
    chain = DHChain(links, gravity=(0.0, -G, 0.0), base=rot_z(-math.pi / 2))
    tau = chain.inverse_dynamics(theta, thetad, thetadd)
    assert good[0] == pytest.approx(tau[0], rel=1e-12)
    assert abs(typo - tau[0]) > 0.1


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_paper001_4dof_leg_lagrange_equals_rnea(seed: int) -> None:
    rng = np.random.default_rng(seed)
    segs = random_segments(rng, 3)
    q, qd, qdd = state(rng, 4)
    izz = float(rng.uniform(0.0, 0.05))
    terms = leg4dof_terms(segs, q, qd, G, hip_rotation_inertia_kgm2=izz)
    assert_terms_match(leg4dof_chain(segs, izz), terms, q, qdd)


def test_paper001_fk_matches_its_equation_4() -> None:
    """p_x = c1 (c234 l3 + c23 l2 + c2 l1) … with c23 = cos(θ2+θ3), as (4) means it."""
    i = (0.01, 0.02, 0.02)
    segs = [Segment(1.0, 0.42, 0.2, i), Segment(1.0, 0.38, 0.2, i), Segment(1.0, 0.19, 0.08, i)]
    chain = leg4dof_chain(segs, 0.01)
    l1, l2, l3 = (s.length_m for s in segs)
    rng = np.random.default_rng(1)
    for _ in range(10):
        t1, t2, t3, t4 = rng.uniform(-2, 2, 4)
        reach = l3 * math.cos(t2 + t3 + t4) + l2 * math.cos(t2 + t3) + l1 * math.cos(t2)
        height = -(l3 * math.sin(t2 + t3 + t4) + l2 * math.sin(t2 + t3) + l1 * math.sin(t2))
        p = chain.fk([t1, t2, t3, t4])[:3, 3]
        np.testing.assert_allclose(
            p, [math.cos(t1) * reach, math.sin(t1) * reach, height], atol=1e-12
        )


def paper001_chain(height_m: float, mass_kg: float) -> DHChain:
    """Paper 001's leg sized by its own percentages (``therapy.anthropometrics`` "baluch")."""
    seg = segment_parameters(height_m, mass_kg, method="baluch")
    links = [DHLink(0.0, 0.0, 0.0)]
    lengths = [0.0]
    for name in ("thigh", "shank", "foot"):
        s = seg[name]
        alpha = -math.pi / 2 if name == "thigh" else 0.0
        links.append(
            DHLink(
                lengths[-1], alpha, 0.0, mass=s.mass_kg, com=(s.com_m, 0, 0), inertia=s.inertia_kgm2
            )
        )
        lengths.append(s.length_m)
    return DHChain(links, "modified", tool=trans(x_m=lengths[-1]))


# a mid-swing state: leg forward, knee bent; 2.6 rad/s on every joint as the paper's (11)
Q001 = np.array([0.2, math.pi / 2 - 0.4, 0.7, -0.2])
QD001 = np.full(4, 2.6)


def energies(height_m: float, mass_kg: float) -> tuple[float, float]:
    chain = paper001_chain(height_m, mass_kg)
    # potential energy relative to the straight standing leg (θ2 = π/2, hanging)
    stand = np.array([0.0, math.pi / 2, 0.0, 0.0])
    pe = float(chain.potential_energy(Q001) - chain.potential_energy(stand))
    return float(chain.kinetic_energy(Q001, QD001)), pe


def test_paper001_energies_linear_in_mass_at_1_6_m() -> None:
    masses = np.linspace(40.0, 120.0, 9)
    ke, pe = np.array([energies(1.6, m) for m in masses]).T
    assert np.all(ke > 0) and np.all(pe > 0)
    for e in (ke, pe):
        fit = np.polyfit(masses, e, 1)
        np.testing.assert_allclose(np.polyval(fit, masses), e, rtol=1e-12)
        assert abs(np.polyval(fit, 0.0)) < 1e-9 * e.max()  # proportional, not only affine


def test_paper001_energies_in_height_at_65_kg() -> None:
    """Potential energy is linear in height. Kinetic energy at fixed joint rates is not:
    every term is m·(k·L)²·θ̇² with L ∝ height, so KE ∝ height² — the paper's Fig. 2 claim of
    linearity holds for the potential energy only (see the report)."""
    heights = np.linspace(1.4, 2.0, 7)
    ke, pe = np.array([energies(h, 65.0) for h in heights]).T
    fit = np.polyfit(heights, pe, 1)
    np.testing.assert_allclose(np.polyval(fit, heights), pe, rtol=1e-12)
    assert abs(np.polyval(fit, 0.0)) < 1e-9 * pe.max()
    np.testing.assert_allclose(ke / heights**2, ke[0] / heights[0] ** 2, rtol=1e-12)
    # and linear in height² is not linear in height: a straight line misses it
    lin = np.polyval(np.polyfit(heights, ke, 1), heights)
    assert np.abs(lin - ke).max() > 1e-4 * ke.max()


def test_leg4dof_takes_anthropometric_segments_directly() -> None:
    seg = segment_parameters(1.6, 65.0, method="baluch")
    segs = [seg[name] for name in ("thigh", "shank", "foot")]
    rng = np.random.default_rng(12)
    q, qd, qdd = state(rng, 4)
    as_own = [Segment(s.mass_kg, s.length_m, s.com_m, s.inertia_kgm2) for s in segs]
    terms = leg4dof_terms(segs, q, qd, G)
    assert_terms_match(leg4dof_chain(as_own, 0.0), terms, q, qdd)
    with pytest.raises(ValueError, match="diagonal"):
        leg4dof_terms([Segment(1.0, 0.4, 0.2, np.ones((3, 3)))] * 3, q, qd)
    with pytest.raises(ValueError, match="segments"):
        planar_2link_terms(as_own, q[:2], qd[:2])
