"""D-H kinematics against the papers' closed forms, finite differences and round trips."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from therapy.kinematics import (
    DHChain,
    DHLink,
    IKError,
    planar_2link_fk,
    planar_2link_ik,
    planar_3link_ik,
    rot_x,
    trans,
)

angles = st.floats(-math.pi, math.pi, allow_nan=False)


def paper000_chain() -> DHChain:
    """Paper 000, Table 2.1 (Craig / modified D-H, mm): joint 1 is the locked waist joint."""
    return DHChain(
        [
            DHLink(a=0.0, alpha=0.0, d=250.0),
            DHLink(a=0.0, alpha=math.pi / 2, d=260.0),
            DHLink(a=410.0, alpha=0.0, d=0.0),
            DHLink(a=390.0, alpha=0.0, d=0.0),
        ],
        convention="modified",
    )


def paper000_fk(t: np.ndarray) -> np.ndarray:
    """Paper 000's closed-form forward kinematics (2-7), transcribed term by term."""
    c1, c2, c3, c4 = np.cos(t)
    s1, s2, s3, s4 = np.sin(t)
    nx = c4 * (c1 * c2 * c3 - c1 * s2 * s3) - s4 * (c1 * c2 * s3 + c1 * s2 * c3)
    ny = c4 * (s1 * c2 * c3 - s1 * s2 * s3) - s4 * (s1 * c2 * s3 + s1 * s2 * c3)
    nz = c4 * (c2 * s3 + s2 * c3) + s4 * (c2 * c3 - s2 * s3)
    ox = -c4 * (c1 * c2 * s3 + c1 * s2 * c3) - s4 * (c1 * c2 * c3 - c1 * s2 * s3)
    oy = -c4 * (s1 * c2 * s3 + s1 * s2 * c3) - s4 * (s1 * c2 * c3 - s1 * s2 * s3)
    oz = c4 * (c2 * c3 - s2 * s3) - s4 * (c2 * s3 + s2 * c3)
    ax, ay, az = s1, -c1, 0.0
    px = 260 * s1 + 410 * c1 * c2 + 390 * c1 * c2 * c3 - 390 * c1 * s2 * s3
    py = 410 * s1 * c2 - 260 * c1 + 390 * s1 * c2 * c3 - 390 * s1 * s2 * s3
    pz = 410 * s2 + 390 * c2 * s3 + 390 * s2 * c3 + 250
    return np.array([[nx, ox, ax, px], [ny, oy, ay, py], [nz, oz, az, pz], [0.0, 0.0, 0.0, 1.0]])


@settings(max_examples=50, deadline=None)
@given(st.lists(angles, min_size=4, max_size=4))
def test_paper000_closed_form_fk_equals_modified_dh(t: list[float]) -> None:
    q = np.array(t)
    np.testing.assert_allclose(paper000_chain().fk(q), paper000_fk(q), atol=1e-9)


@pytest.mark.parametrize(
    ("theta", "expected"),
    [((math.pi / 4, -math.pi / 4), (78.28, 28.28)), ((math.pi / 6, -math.pi / 6), (84.641, 20.0))],
)
def test_paper003_worked_numbers(theta: tuple[float, float], expected: tuple[float, float]) -> None:
    chain = DHChain([DHLink(a=40.0, alpha=0.0, d=0.0), DHLink(a=50.0, alpha=0.0, d=0.0)])
    t = chain.fk(np.array(theta))
    # the paper prints 2 to 3 decimals
    assert t[0, 3] == pytest.approx(expected[0], abs=5e-3)
    assert t[1, 3] == pytest.approx(expected[1], abs=5e-3)
    assert planar_2link_fk(*theta, 40.0, 50.0) == pytest.approx((t[0, 3], t[1, 3]), abs=1e-12)
    # orientation is the summed angle (paper's T)
    np.testing.assert_allclose(t[:3, :3], np.eye(3), atol=1e-12)


def random_chain(seed: int, convention: str, kinds: str) -> DHChain:
    rng = np.random.default_rng(seed)
    links = [
        DHLink(
            a=float(rng.uniform(-0.5, 0.5)),
            alpha=float(rng.uniform(-math.pi, math.pi)),
            d=float(rng.uniform(-0.3, 0.3)),
            offset=float(rng.uniform(-1, 1)),
            kind="prismatic" if k == "P" else "revolute",
            theta=float(rng.uniform(-1, 1)),
        )
        for k in kinds
    ]
    base = trans(0.1, -0.2, 0.9) @ rot_x(0.3)
    tool = trans(0.05, 0.0, 0.12)
    return DHChain(links, convention, base=base, tool=tool)  # type: ignore[arg-type]


def _rot_log(r: np.ndarray) -> np.ndarray:
    """Axis-angle of a small rotation matrix (skew part suffices for finite differences)."""
    return 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])


@pytest.mark.parametrize("convention", ["standard", "modified"])
@pytest.mark.parametrize("kinds", ["RRRR", "RPRRPR"])
def test_jacobian_matches_finite_differences(convention: str, kinds: str) -> None:
    chain = random_chain(1, convention, kinds)
    rng = np.random.default_rng(2)
    h = 1e-6
    for _ in range(5):
        q = rng.uniform(-1.5, 1.5, chain.n)
        jac = chain.jacobian(q)
        t0 = chain.fk(q)
        num = np.empty((6, chain.n))
        for j in range(chain.n):
            dq = np.zeros(chain.n)
            dq[j] = h
            tp, tm = chain.fk(q + dq), chain.fk(q - dq)
            num[:3, j] = (tp[:3, 3] - tm[:3, 3]) / (2 * h)
            num[3:, j] = (
                _rot_log(tp[:3, :3] @ t0[:3, :3].T) - _rot_log(tm[:3, :3] @ t0[:3, :3].T)
            ) / (2 * h)
        np.testing.assert_allclose(jac, num, atol=1e-7)


def test_fk_all_and_batch_agree_with_single_calls() -> None:
    chain = random_chain(3, "standard", "RRPR")
    qs = np.random.default_rng(4).uniform(-1, 1, (6, chain.n))
    batch = chain.fk(qs)
    frames = chain.fk_all(qs)
    jb = chain.jacobian(qs)
    for k, q in enumerate(qs):
        np.testing.assert_allclose(batch[k], chain.fk(q), atol=1e-14)
        np.testing.assert_allclose(frames[k, -1] @ chain.tool, chain.fk(q), atol=1e-14)
        np.testing.assert_allclose(frames[k, 0], chain.base, atol=1e-14)
        np.testing.assert_allclose(jb[k], chain.jacobian(q), atol=1e-14)
        # frame i = frame i-1 · T_i(q_i): the D-H definition, link by link
        t = chain.base
        for i, link in enumerate(chain.links):
            t = t @ link.transform(q[i], "standard")
            np.testing.assert_allclose(frames[k, i + 1], t, atol=1e-13)


def test_prismatic_joint_translates_along_its_axis() -> None:
    chain = DHChain(
        [DHLink(0.0, -math.pi / 2, 0.0), DHLink(0.0, 0.0, 0.2, kind="prismatic")], "standard"
    )
    p0 = chain.fk([0.3, 0.0])[:3, 3]
    p1 = chain.fk([0.3, 0.05])[:3, 3]
    z_axis = chain.fk_all([0.3, 0.0])[1, :3, 2]  # standard D-H: joint 2 moves along z_1
    np.testing.assert_allclose(p1 - p0, 0.05 * z_axis, atol=1e-14)


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_numeric_ik_round_trip_full_pose(convention: str) -> None:
    chain = random_chain(5, convention, "RRRRRR")
    rng = np.random.default_rng(6)
    for _ in range(3):
        q_true = rng.uniform(-1.2, 1.2, chain.n)
        target = chain.fk(q_true)
        q = chain.ik(target, q0=q_true + rng.normal(0, 0.2, chain.n))
        np.testing.assert_allclose(chain.fk(q), target, atol=1e-8)


def test_numeric_ik_position_only_respects_joint_limits() -> None:
    lim = (-0.2, 1.6)
    chain = DHChain(
        [
            DHLink(0.0, math.pi / 2, 0.0, qlim=(-0.5, 0.5)),
            DHLink(0.42, 0.0, 0.0, qlim=lim),
            DHLink(0.40, 0.0, 0.0, qlim=(0.0, 2.3)),
            DHLink(0.10, 0.0, 0.0, qlim=(-0.3, 0.3)),
        ]
    )
    rng = np.random.default_rng(7)
    for _ in range(5):
        q_true = rng.uniform(chain.qlim[:, 0], chain.qlim[:, 1])
        p = chain.fk(q_true)[:3, 3]
        q = chain.ik(p)
        assert chain.within_limits(q)
        np.testing.assert_allclose(chain.fk(q)[:3, 3], p, atol=1e-8)


def test_ik_unreachable_raises_clear_error() -> None:
    chain = DHChain([DHLink(0.4, 0.0, 0.0), DHLink(0.4, 0.0, 0.0)])
    with pytest.raises(IKError, match="unreachable"):
        chain.ik(np.array([1.0, 0.0, 0.0]), restarts=3)
    # reachable without limits, not with them: a knee that cannot bend enough
    limited = DHChain([DHLink(0.4, 0.0, 0.0), DHLink(0.4, 0.0, 0.0, qlim=(0.0, 0.5))])
    with pytest.raises(IKError) as info:
        limited.ik(np.array([0.2, 0.1, 0.0]), restarts=3)
    assert info.value.residual > 1e-3
    assert isinstance(info.value, ValueError)
    with pytest.raises(IKError, match="annulus"):
        planar_2link_ik(1.0, 0.0, 0.4, 0.4)


@settings(max_examples=60, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(0.05, math.pi - 0.05))
def test_planar_2link_ik_both_branches(q1: float, q2_abs: float) -> None:
    l1, l2 = 0.496, 0.396  # paper 004's thigh and shank
    for q2 in (q2_abs, -q2_abs):
        x, y = planar_2link_fk(q1, q2, l1, l2)
        up, down = planar_2link_ik(x, y, l1, l2)
        assert up[1] >= 0 >= down[1]
        for sol in (up, down):
            assert planar_2link_fk(*sol, l1, l2) == pytest.approx((x, y), abs=1e-12)
        sol = up if q2 > 0 else down
        assert math.remainder(sol[0] - q1, math.tau) == pytest.approx(0.0, abs=1e-9)
        assert sol[1] == pytest.approx(q2, abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3))
def test_planar_3link_ik_with_foot_pitch(q: list[float]) -> None:
    l1, l2, l3 = 0.42, 0.40, 0.15
    if abs(q[1]) < 0.05:
        q[1] = 0.3
    chain = DHChain([DHLink(l1, 0.0, 0.0), DHLink(l2, 0.0, 0.0), DHLink(l3, 0.0, 0.0)])
    t = chain.fk(np.array(q))
    phi = sum(q)
    sols = planar_3link_ik(t[0, 3], t[1, 3], phi, l1, l2, l3)
    for sol in sols:
        np.testing.assert_allclose(chain.fk(np.array(sol)), t, atol=1e-10)
    assert any(np.allclose(sol, q, atol=1e-8) for sol in sols)


def test_bad_inputs_are_rejected_with_the_field_named() -> None:
    with pytest.raises(ValueError, match="kind"):
        DHLink(0.1, 0.0, 0.0, kind="ball")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="mass"):
        DHLink(0.1, 0.0, 0.0, mass=-1.0)
    with pytest.raises(ValueError, match="qlim"):
        DHLink(0.1, 0.0, 0.0, qlim=(1.0, 0.0))
    with pytest.raises(ValueError, match="inertia"):
        DHLink(0.1, 0.0, 0.0, inertia=[[1, 2, 0], [0, 1, 0], [0, 0, 1]])
    chain = DHChain([DHLink(0.1, 0.0, 0.0)])
    with pytest.raises(ValueError, match="q must have shape"):
        chain.fk([0.1, 0.2])
    with pytest.raises(ValueError, match="finite"):
        chain.fk([math.nan])
    with pytest.raises(ValueError, match="convention"):
        DHChain([DHLink(0.1, 0.0, 0.0)], "craig")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="base"):
        DHChain([DHLink(0.1, 0.0, 0.0)], base=np.ones((4, 4)))


def test_named_configurations() -> None:
    chain = DHChain([DHLink(0.4, 0.0, 0.0), DHLink(0.4, 0.0, 0.0)], named={"bent": [0.1, 0.5]})
    np.testing.assert_array_equal(chain.named["bent"], [0.1, 0.5])
    np.testing.assert_array_equal(chain.qz, [0.0, 0.0])
    with pytest.raises(ValueError, match="named"):
        DHChain([DHLink(0.4, 0.0, 0.0)], named={"bad": [0.1, 0.2]})


def test_jacobian_in_base_and_tool_frames() -> None:
    chain = random_chain(8, "modified", "RRPRR")
    q = np.random.default_rng(9).uniform(-1, 1, chain.n)
    jw = chain.jacobian(q)
    rb, rt = chain.base[:3, :3], chain.fk(q)[:3, :3]
    for frame, r in (("base", rb), ("tool", rt)):
        j = chain.jacobian(q, frame=frame)  # type: ignore[arg-type]
        np.testing.assert_allclose(r @ j[:3], jw[:3], atol=1e-13)
        np.testing.assert_allclose(r @ j[3:], jw[3:], atol=1e-13)
    with pytest.raises(ValueError, match="frame"):
        chain.jacobian(q, frame="ee")  # type: ignore[arg-type]


@pytest.mark.parametrize("position_only", [True, False])
def test_full_7dof_device_ik_round_trip_within_limits(position_only: bool) -> None:
    """The 8-joint leg (prismatic knee) of the full-7dof profile: targets from random
    configurations inside its range of motion are reached without leaving it."""
    from therapy.devices import load_device

    chain = load_device("full-7dof").chain({"height_m": 1.75, "mass_kg": 70.0})
    rng = np.random.default_rng(11)
    for _ in range(4):
        q_true = rng.uniform(chain.qlim[:, 0], chain.qlim[:, 1])
        pose = chain.fk(q_true)
        target = pose[:3, 3] if position_only else pose
        q = chain.ik(target)
        assert chain.within_limits(q)
        got = chain.fk(q)
        np.testing.assert_allclose(got[:3, 3], pose[:3, 3], atol=1e-8)
        if not position_only:
            np.testing.assert_allclose(got[:3, :3], pose[:3, :3], atol=1e-8)


@settings(max_examples=40, deadline=None)
@given(st.floats(-1.0, 1.0), st.floats(0.2, 2.5), st.floats(0.1, 2.0), st.floats(-1.0, 1.0))
def test_paper001_analytic_ik_round_trip(t1: float, t2: float, t3: float, t4: float) -> None:
    from therapy.kinematics import leg4dof_ik

    l1, l2, l3 = 0.416, 0.384, 0.192
    chain = DHChain(
        [
            DHLink(0.0, 0.0, 0.0),
            DHLink(0.0, -math.pi / 2, 0.0),
            DHLink(l1, 0.0, 0.0),
            DHLink(l2, 0.0, 0.0),
        ],
        "modified",
        tool=trans(x_m=l3),
    )
    q = np.array([t1, t2, t3, t4])
    t = chain.fk(q)
    x, y, z = t[:3, 3]
    reach = l1 * math.cos(t2) + l2 * math.cos(t2 + t3) + l3 * math.cos(t2 + t3 + t4)
    assume(reach > 1e-3)  # the foot in front of the rotation axis: the branch returned
    sols = leg4dof_ik(x, y, z, t2 + t3 + t4, l1, l2, l3)
    for sol in sols:
        np.testing.assert_allclose(chain.fk(np.array(sol))[:3, 3], t[:3, 3], atol=1e-10)
        np.testing.assert_allclose(chain.fk(np.array(sol))[:3, :3], t[:3, :3], atol=1e-10)
    assert any(
        np.allclose(np.remainder(np.array(s) - q + math.pi, math.tau) - math.pi, 0, atol=1e-8)
        for s in sols
    )


def test_links_compare_by_value() -> None:
    a = DHLink(0.1, 0.2, 0.0, mass=1.0, inertia=np.diag([0.1, 0.2, 0.3]))
    b = DHLink(0.1, 0.2, 0.0, mass=1.0, inertia=[0.1, 0.2, 0.3])
    assert a == b and hash(a) == hash(b)
    assert a != DHLink(0.1, 0.2, 0.0, mass=1.0)
    assert len({a, b}) == 1
