"""RNEA and the algorithms on it: identities, an independent engine (MuJoCo), conventions."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.chain_mjcf import chain_to_mjcf
from therapy.devices import list_devices, load_device
from therapy.dynamics import (
    bias_torque,
    coriolis_matrix,
    kinetic_energy,
    mass_matrix,
    mass_matrix_derivative,
    rnea,
)
from therapy.kinematics import DHChain, DHLink, rot_x, trans
from therapy.kinematics._chain import JointKind


def box_inertia(rng: np.random.Generator, mass_kg: float) -> np.ndarray:
    """A physical inertia (a rotated solid box) about its centre of mass."""
    x, y, z = rng.uniform(0.03, 0.4, 3)
    d = mass_kg / 12.0 * np.diag([y * y + z * z, x * x + z * z, x * x + y * y])
    rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return rot @ d @ rot.T


def random_chain(seed: int, convention: str, kinds: str, massless: str = "") -> DHChain:
    """Random geometry and mass properties; links whose index is in ``massless`` get none."""
    rng = np.random.default_rng(seed)
    links = []
    for i, k in enumerate(kinds):
        mass = 0.0 if str(i) in massless else float(rng.uniform(0.3, 6.0))
        links.append(
            DHLink(
                a=float(rng.uniform(-0.4, 0.4)),
                alpha=float(rng.uniform(-math.pi, math.pi)),
                d=float(rng.uniform(-0.3, 0.3)),
                offset=float(rng.uniform(-1, 1)),
                kind="prismatic" if k == "P" else "revolute",
                theta=float(rng.uniform(-1, 1)),
                mass=mass,
                com=tuple(rng.uniform(-0.15, 0.15, 3)),
                inertia=box_inertia(rng, mass) if mass else np.zeros((3, 3)),
            )
        )
    base = trans(0.1, -0.05, 0.95) @ rot_x(0.2)
    return DHChain(links, convention, gravity=(0.3, -0.2, -9.81), base=base)  # type: ignore[arg-type]


CHAINS = {
    "std-RRR": random_chain(10, "standard", "RRR"),
    "mod-RPRR": random_chain(11, "modified", "RPRR"),
    "std-RRPRRR": random_chain(12, "standard", "RRPRRR", massless="0"),
    "mod-RRRRPRRR": random_chain(13, "modified", "RRRRPRRR", massless="01"),
}
chain_names = st.sampled_from(sorted(CHAINS))
state = st.integers(0, 2**32 - 1)


def draw_state(chain: DHChain, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (
        rng.uniform(-math.pi, math.pi, chain.n),
        rng.uniform(-3, 3, chain.n),
        rng.uniform(-10, 10, chain.n),
    )


@settings(max_examples=25, deadline=None)
@given(chain_names, state)
def test_mass_matrix_symmetric_positive_definite(name: str, seed: int) -> None:
    chain = CHAINS[name]
    q, _, _ = draw_state(chain, seed)
    m = mass_matrix(chain, q[None])[0]  # RNEA columns: nothing forces symmetry
    scale = np.abs(m).max()
    np.testing.assert_allclose(m, m.T, rtol=0, atol=1e-12 * scale)
    assert np.linalg.eigvalsh(0.5 * (m + m.T)).min() > 0
    # the one-sample path is the composite-rigid-body algorithm: a second method
    np.testing.assert_allclose(mass_matrix(chain, q), m, rtol=0, atol=1e-12 * scale)


@settings(max_examples=25, deadline=None)
@given(chain_names, state)
def test_velocity_torque_is_coriolis_matrix_times_qd(name: str, seed: int) -> None:
    chain = CHAINS[name]
    q, qd, _ = draw_state(chain, seed)
    lhs = rnea(chain, q, qd, np.zeros(chain.n)) - chain.gravity_torque(q)
    rhs = coriolis_matrix(chain, q, qd) @ qd
    np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-10 * max(1.0, np.abs(lhs).max()))


@settings(max_examples=25, deadline=None)
@given(chain_names, state)
def test_mdot_minus_2c_is_skew_symmetric(name: str, seed: int) -> None:
    chain = CHAINS[name]
    q, qd, _ = draw_state(chain, seed)
    c = coriolis_matrix(chain, q, qd)
    # Ṁ by central differences: independent of the complex step used inside coriolis_matrix
    h = 1e-6
    mdot_fd = (mass_matrix(chain, q + h * qd) - mass_matrix(chain, q - h * qd)) / (2 * h)
    mdot = mass_matrix_derivative(chain, q, qd)
    np.testing.assert_allclose(mdot, mdot_fd, rtol=0, atol=1e-6 * max(1.0, np.abs(mdot).max()))
    s = mdot - 2 * c
    np.testing.assert_allclose(s, -s.T, rtol=0, atol=1e-10 * max(1.0, np.abs(s).max()))
    # skew ⇒ qdᵀ(Ṁ − 2C)qd = 0: the passivity property controllers rely on
    assert abs(qd @ s @ qd) < 1e-9 * max(1.0, np.abs(s).max()) * (qd @ qd)


@settings(max_examples=25, deadline=None)
@given(chain_names, state)
def test_forward_dynamics_inverts_inverse_dynamics(name: str, seed: int) -> None:
    chain = CHAINS[name]
    q, qd, qdd = draw_state(chain, seed)
    tau = chain.inverse_dynamics(q, qd, qdd)
    np.testing.assert_allclose(chain.forward_dynamics(q, qd, tau), qdd, rtol=0, atol=1e-8)
    np.testing.assert_allclose(
        tau, mass_matrix(chain, q) @ qdd + bias_torque(chain, q, qd), rtol=1e-12, atol=1e-10
    )


@settings(max_examples=15, deadline=None)
@given(chain_names, state)
def test_power_balance_d_energy_dt_equals_qd_tau(name: str, seed: int) -> None:
    """Energies from link velocities and heights, RNEA from forces: two independent routes."""
    chain = CHAINS[name]
    q, qd, qdd = draw_state(chain, seed)
    tau = chain.inverse_dynamics(q, qd, qdd)
    h = 1e-6

    def energy(s: float) -> float:
        qs, qds = q + s * qd + 0.5 * s * s * qdd, qd + s * qdd
        return float(chain.kinetic_energy(qs, qds) + chain.potential_energy(qs))

    power = (energy(h) - energy(-h)) / (2 * h)
    assert power == pytest.approx(float(qd @ tau), rel=1e-6, abs=1e-6)
    ke = kinetic_energy(chain, q, qd)
    assert ke == pytest.approx(0.5 * qd @ mass_matrix(chain, q) @ qd, rel=1e-12)


def test_trajectory_batch_equals_sample_by_sample() -> None:
    chain = CHAINS["mod-RRRRPRRR"]
    rng = np.random.default_rng(3)
    q, qd, qdd = (rng.normal(size=(20, chain.n)) for _ in range(3))
    tau = chain.inverse_dynamics(q, qd, qdd)
    assert tau.shape == (20, chain.n)
    for k in range(20):
        np.testing.assert_allclose(tau[k], chain.inverse_dynamics(q[k], qd[k], qdd[k]), atol=1e-12)
    mb, cb = chain.mass_matrix(q), chain.coriolis_matrix(q, qd)
    np.testing.assert_allclose(mb[7], chain.mass_matrix(q[7]), atol=1e-12)
    np.testing.assert_allclose(cb[7], chain.coriolis_matrix(q[7], qd[7]), atol=1e-12)
    np.testing.assert_allclose(chain.forward_dynamics(q, qd, tau), qdd, atol=1e-8)
    with pytest.raises(ValueError, match="samples"):
        chain.inverse_dynamics(q, qd[:5], qdd)


def to_modified(chain: DHChain) -> DHChain:
    """The same physical chain written with modified (Craig) D-H parameters.

    Standard frame i sits at joint i+1 (distal); modified frame i at joint i. The factor
    Tx(a_i) Rx(alpha_i) moves to the next link, the tool absorbs the last one, and mass
    properties are re-expressed in the proximal frame.
    """
    links = []
    prev_a, prev_alpha = 0.0, 0.0
    for link in chain.links:
        shift = trans(x_m=link.a) @ rot_x(link.alpha)
        r, p = shift[:3, :3], shift[:3, 3]
        links.append(
            DHLink(
                a=prev_a,
                alpha=prev_alpha,
                d=link.d,
                offset=link.offset,
                kind=link.kind,
                theta=link.theta,
                mass=link.mass,
                com=tuple(r @ np.asarray(link.com) + p),
                inertia=r @ link.inertia @ r.T,
            )
        )
        prev_a, prev_alpha = link.a, link.alpha
    last = chain.links[-1]
    tool = trans(x_m=last.a) @ rot_x(last.alpha) @ chain.tool
    return DHChain(links, "modified", gravity=chain.gravity, base=chain.base, tool=tool)


@pytest.mark.parametrize("name", ["std-RRR", "std-RRPRRR"])
def test_standard_and_modified_conventions_of_one_chain_agree(name: str) -> None:
    std = CHAINS[name]
    mod = to_modified(std)
    rng = np.random.default_rng(5)
    q, qd, qdd = (rng.normal(size=(10, std.n)) for _ in range(3))
    np.testing.assert_allclose(mod.fk(q), std.fk(q), atol=1e-13)
    np.testing.assert_allclose(mod.jacobian(q), std.jacobian(q), atol=1e-13)
    np.testing.assert_allclose(
        mod.inverse_dynamics(q, qd, qdd), std.inverse_dynamics(q, qd, qdd), rtol=1e-11, atol=1e-11
    )
    np.testing.assert_allclose(mod.com_positions(q), std.com_positions(q), atol=1e-13)


def full_7dof_chain(thigh_m: float = 0.41, shank_m: float = 0.49, foot_m: float = 0.26) -> DHChain:
    """Paper 002's Table 6 shape (modified D-H): 7 revolute joints and the prismatic knee.

    hip abduction, hip flexion, hip rotation, knee flexion, knee displacement (prismatic),
    shank rotation, ankle dorsiflexion, ankle pronation. Segment masses as Table 7's subject;
    the first two links and the knee slider are light exoskeleton parts.
    """
    rng = np.random.default_rng(7)
    half = math.pi / 2

    def link(
        alpha: float,
        d: float,
        name: str,
        mass: float = 0.0,
        com: tuple[float, float, float] = (0.0, 0.0, 0.0),
        offset: float = 0.0,
        kind: JointKind = "revolute",
    ) -> DHLink:
        inertia = box_inertia(rng, mass) if mass else np.zeros((3, 3))
        return DHLink(
            0.0,
            alpha,
            d,
            offset,
            kind,
            mass,
            com,
            inertia,
            name=name,
        )

    links = [
        link(0.0, 0.0, "hip_abduction", 0.6, (0.02, 0.0, 0.01)),
        link(half, 0.0, "hip_flexion", offset=half),
        link(half, thigh_m, "hip_rotation", 5.65, (0.0, 0.0, -0.24)),
        link(half, 0.0, "knee_flexion", 0.4, (0.01, 0.0, 0.0)),
        link(0.0, 0.0, "knee_displacement", 0.3, (0.0, 0.0, 0.01), kind="prismatic"),
        link(half, shank_m, "shank_rotation", 3.48, (0.0, 0.0, -0.3)),
        link(half, 0.0, "ankle_dorsiflexion"),
        link(half, foot_m, "ankle_pronation", 0.93, (0.0, 0.0, -0.13), offset=half),
    ]
    return DHChain(links, "modified", base=trans(z_m=0.95) @ rot_x(math.pi), tool=trans(z_m=0.04))


def test_full_7dof_chain_against_mujoco_mj_inverse() -> None:
    chain = full_7dof_chain()
    model = mujoco.MjModel.from_xml_string(chain_to_mjcf(chain, "leg"))
    data = mujoco.MjData(model)
    assert model.nv == chain.n == 8
    assert model.jnt_type[4] == mujoco.mjtJoint.mjJNT_SLIDE
    rng = np.random.default_rng(8)
    for _ in range(20):
        q = rng.uniform(-1.5, 1.5, chain.n)
        q[4] = rng.uniform(-0.02, 0.02)  # metres
        qd, qdd = rng.uniform(-4, 4, chain.n), rng.uniform(-20, 20, chain.n)
        data.qpos[:], data.qvel[:], data.qacc[:] = q, qd, qdd
        mujoco.mj_inverse(model, data)
        tau = chain.inverse_dynamics(q, qd, qdd)
        np.testing.assert_allclose(tau, data.qfrc_inverse, rtol=0, atol=1e-8 * np.abs(tau).max())
        # same kinematics too: tool site and MuJoCo's own mass matrix
        mujoco.mj_forward(model, data)
        site = model.site("leg_tool").id
        np.testing.assert_allclose(data.site_xpos[site], chain.fk(q)[:3, 3], atol=1e-12)
        full = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, full)
        np.testing.assert_allclose(chain.mass_matrix(q), full, atol=1e-10)


@pytest.mark.parametrize("name", sorted(CHAINS))
def test_random_chains_against_mujoco(name: str) -> None:
    chain = CHAINS[name]
    model = mujoco.MjModel.from_xml_string(chain_to_mjcf(chain, name.replace("-", "_")))
    data = mujoco.MjData(model)
    rng = np.random.default_rng(9)
    for _ in range(5):
        q, qd, qdd = (rng.uniform(-2, 2, chain.n) for _ in range(3))
        data.qpos[:], data.qvel[:], data.qacc[:] = q, qd, qdd
        mujoco.mj_inverse(model, data)
        tau = chain.inverse_dynamics(q, qd, qdd)
        np.testing.assert_allclose(tau, data.qfrc_inverse, rtol=0, atol=1e-8 * np.abs(tau).max())


def test_gravity_torque_holds_a_hanging_pendulum() -> None:
    """A 2 kg point at 0.5 m on a horizontal arm needs m g l = 9.81 N·m; hanging, none."""
    chain = DHChain(
        [DHLink(0.5, 0.0, 0.0, mass=2.0, com=(0.0, 0.0, 0.0))],
        base=rot_x(math.pi / 2),  # joint axis horizontal: the arm swings in the x–z plane
    )
    assert chain.gravity_torque([0.0])[0] == pytest.approx(2.0 * 9.81 * 0.5, rel=1e-12)
    assert chain.gravity_torque([-math.pi / 2])[0] == pytest.approx(0.0, abs=1e-12)


def test_singular_mass_matrix_is_reported() -> None:
    chain = DHChain([DHLink(0.5, 0.0, 0.0, mass=1.0), DHLink(0.5, 0.0, 0.0)])
    with pytest.raises(ValueError, match="singular"):
        chain.forward_dynamics([0.0, 0.0], [0.0, 0.0], [0.0, 0.0])


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("device", list_devices())
def test_device_profile_chains_against_mujoco(device: str, side: str) -> None:
    """Every device's leg (incl. full-7dof's prismatic knee) as built by its profile."""
    chain = load_device(device).chain({"height_m": 1.72, "mass_kg": 68.0}, side=side)
    model = mujoco.MjModel.from_xml_string(chain_to_mjcf(chain, device.replace("-", "_")))
    data = mujoco.MjData(model)
    rng = np.random.default_rng(10)
    for _ in range(5):
        q, qd, qdd = (rng.uniform(-1.5, 1.5, chain.n) for _ in range(3))
        q[np.array(chain.joint_kinds) == "prismatic"] *= 0.01
        data.qpos[:], data.qvel[:], data.qacc[:] = q, qd, qdd
        mujoco.mj_inverse(model, data)
        tau = chain.inverse_dynamics(q, qd, qdd)
        np.testing.assert_allclose(tau, data.qfrc_inverse, rtol=0, atol=1e-8 * np.abs(tau).max())


def test_mujoco_forward_dynamics_matches_ours_and_mjcf_options() -> None:
    chain = load_device("full-7dof").chain({"height_m": 1.8, "mass_kg": 80.0})
    xml = chain_to_mjcf(chain, "leg", limits=True)
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    lim = chain.qlim
    np.testing.assert_allclose(model.jnt_range, lim, atol=1e-15)
    assert all(model.jnt_limited)
    assert [model.joint(i).name for i in range(model.njnt)] == [
        f"leg_{name}" for name in chain.joint_names
    ]
    rng = np.random.default_rng(13)
    for _ in range(5):
        q = rng.uniform(
            lim[:, 0] + 0.01 * (lim[:, 1] - lim[:, 0]), lim[:, 1] - 0.01 * (lim[:, 1] - lim[:, 0])
        )
        qd, tau = rng.uniform(-2, 2, chain.n), rng.uniform(-30, 30, chain.n)
        data.qpos[:], data.qvel[:], data.qfrc_applied[:] = q, qd, tau
        mujoco.mj_forward(model, data)
        assert data.nefc == 0  # inside the limits: no constraint force
        np.testing.assert_allclose(
            chain.forward_dynamics(q, qd, tau), data.qacc, rtol=1e-8, atol=1e-7
        )
    with pytest.raises(ValueError, match="name"):
        chain_to_mjcf(chain, "two words")


def test_tool_wrench_torque_matches_mujoco_apply_ft() -> None:
    """A ground-reaction-like wrench on the sole: Jᵀ w against MuJoCo's mj_applyFT."""
    chain = load_device("full-7dof").chain({"height_m": 1.7, "mass_kg": 70.0})
    model = mujoco.MjModel.from_xml_string(chain_to_mjcf(chain, "leg"))
    data = mujoco.MjData(model)
    site = model.site("leg_tool")
    rng = np.random.default_rng(14)
    qs, ws = rng.uniform(-0.5, 0.5, (6, chain.n)), rng.uniform(-300, 300, (6, 6))
    batch = chain.tool_wrench_torque(qs, ws)
    for q, w, tau_b in zip(qs, ws, batch, strict=True):
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        qfrc = np.zeros(model.nv)
        point = data.site_xpos[site.id].copy()
        mujoco.mj_applyFT(model, data, w[:3].copy(), w[3:].copy(), point, site.bodyid[0], qfrc)
        tau = chain.tool_wrench_torque(q, w)
        np.testing.assert_allclose(tau, qfrc, rtol=0, atol=1e-9 * np.abs(qfrc).max())
        np.testing.assert_allclose(tau_b, tau, atol=1e-12)
    with pytest.raises(ValueError, match="wrench"):
        chain.tool_wrench_torque(qs[0], np.zeros(3))
