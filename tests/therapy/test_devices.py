"""Device profiles: loading, chains in the clinical convention, limits, lengths, mirroring."""

from __future__ import annotations

import math

import numpy as np
import pytest

from therapy.anthropometrics import ANKLE_FROM_HEEL_FRAC, segment_parameters
from therapy.devices import DeviceProfile, list_devices, load_device

NAMES = ("full-7dof", "hemiplegic-2dof", "hiprot-4dof", "loadcarry-2dof", "treadmill-3dof")
CONTRACT_JOINTS = (
    "hip_abduction",
    "hip_flexion",
    "hip_rotation",
    "knee_flexion",
    "knee_displacement",
    "shank_rotation",
    "ankle_dorsiflexion",
    "ankle_pronation",
)
PATIENT = {"height_m": 1.75, "mass_kg": 75.0}
M = np.diag([1.0, -1.0, 1.0])


def _q(profile: DeviceProfile, **deg: float) -> np.ndarray:
    q = np.zeros(profile.n)
    for name, value in deg.items():
        q[profile.leg_joint_names.index(name)] = math.radians(value)
    return q


def _origin(profile: DeviceProfile, chain_q: np.ndarray, joint: str, side: str = "right"):
    chain = profile.chain(PATIENT, side=side)
    return chain.fk_all(chain_q)[profile.leg_joint_names.index(joint) + 1][:3, 3]


def test_profiles_are_independent_copies() -> None:
    a = load_device("treadmill-3dof")
    before = a.gains["pd"]["kp"][0]
    a.gains["pd"]["kp"][0] = -1.0
    assert load_device("treadmill-3dof").gains["pd"]["kp"][0] == before > 0


def test_the_five_devices_are_listed() -> None:
    assert tuple(list_devices()) == NAMES
    with pytest.raises(ValueError, match="unknown device"):
        load_device("exo-9000")


@pytest.mark.parametrize("name", NAMES)
def test_profile_loads_and_chain_matches(name: str) -> None:
    p = load_device(name)
    assert p.name == name and p.title and p.paper
    assert set(p.leg_joint_names) <= set(CONTRACT_JOINTS)
    assert len(set(p.leg_joint_names)) == p.n
    for side in ("right", "left"):
        chain = p.chain(PATIENT, side=side)
        assert chain.n == p.n
        assert chain.joint_names == p.leg_joint_names
        assert chain.convention == p.convention
    assert p.device_joint_names()[: p.n] == tuple(f"left_{j}" for j in p.leg_joint_names)
    assert p.device_joint_names()[p.n :] == tuple(f"right_{j}" for j in p.leg_joint_names)
    # gains: one value per actuated joint of a leg
    n_act = len(p.actuated_leg_joint_names)
    assert "computed_torque" in p.gains and "pd" in p.gains
    for gains in p.gains.values():
        for key, value in gains.items():
            if isinstance(value, list) and not key.endswith("_range"):
                assert len(value) == n_act, (name, key)


def test_full_7dof_uses_every_contract_joint_in_order() -> None:
    p = load_device("full-7dof")
    assert p.leg_joint_names == CONTRACT_JOINTS
    assert p.joint("knee_displacement").kind == "prismatic"
    assert not p.joint("knee_displacement").actuated
    assert len(p.actuated_leg_joint_names) == 7
    ct = p.gains["computed_torque"]
    assert ct["kp"] == [500.0] * 7 and ct["kd"] == [10.0] * 7


@pytest.mark.parametrize("name", NAMES)
def test_rom_within_mechanical_limits(name: str) -> None:
    p = load_device(name)
    for j in p.joints:
        (rlo, rhi), (mlo, mhi) = j.rom_rad, j.mech_limit_rad
        assert mlo <= rlo < rhi <= mhi, j.name
        if j.actuator is not None:
            a = j.actuator
            assert 0 < a.rated_torque_nm <= a.peak_torque_nm and a.max_speed_rad_s > 0
    chain = p.chain(PATIENT)
    assert np.allclose(chain.qlim, [j.rom_rad for j in p.joints])


def test_patient_rom_override_is_clipped_to_mechanical_limits() -> None:
    p = load_device("treadmill-3dof")
    rom = p.rom_rad({**PATIENT, "rom_rad": {"knee_flexion": (-1.0, 1.0)}})
    assert rom["knee_flexion"] == (p.joint("knee_flexion").mech_limit_rad[0], 1.0)
    with pytest.raises(ValueError, match="unknown joint"):
        p.rom_rad({**PATIENT, "rom_rad": {"elbow": (0, 1)}})
    with pytest.raises(ValueError, match="knee_flexion"):
        p.rom_rad({**PATIENT, "rom_rad": {"knee_flexion": (1.0, 0.0)}})


def test_segment_lengths_clamped_to_the_adjustable_range() -> None:
    p = load_device("treadmill-3dof")
    assert p.segment_length_range_m["thigh"] == (0.35, 0.47)
    assert p.segment_length_range_m["shank"] == (0.33, 0.45)
    tall = p.segment_lengths_m({"height_m": 2.2, "mass_kg": 100.0})
    short = p.segment_lengths_m({"height_m": 1.2, "mass_kg": 30.0})
    assert (tall["thigh"], tall["shank"]) == (0.47, 0.45)
    assert (short["thigh"], short["shank"]) == (0.35, 0.33)
    mid = p.segment_lengths_m(PATIENT)
    segs = segment_parameters(1.75, 75.0, p.anthropometrics_method)
    assert mid["thigh"] == pytest.approx(segs["thigh"].length_m)  # 0.429 m: inside the range
    # the chain uses them: the knee sits one clamped thigh below the hip
    chain = p.chain({"height_m": 2.2, "mass_kg": 100.0})
    knee = chain.fk_all(chain.qz)[2][:3, 3]
    assert knee == pytest.approx([0.0, 0.0, -0.47], abs=1e-12)
    # no patient: the paper's a2 = 410, a3 = 390 mm
    assert p.segment_lengths_m(None)["thigh"] == 0.41
    assert p.segment_lengths_m(None)["shank"] == 0.39


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("side", ["right", "left"])
def test_clinical_sign_convention(name: str, side: str) -> None:
    p = load_device(name)
    chain = p.chain(PATIENT, side=side)
    lengths = p.segment_lengths_m(PATIENT)
    # standing: knee below the hip, tool on the sole with world axes
    stand = chain.fk(chain.qz)
    leg = lengths["thigh"] + lengths["shank"] + lengths["ankle_height"]
    assert stand[:3, 3] == pytest.approx([0, 0, -leg], abs=1e-12)
    assert np.allclose(stand[:3, :3], np.eye(3), atol=1e-12)
    # hip flexion +90°: the knee comes forward, at hip height
    knee = _origin(p, _q(p, hip_flexion=90), "knee_flexion", side)
    assert knee == pytest.approx([lengths["thigh"], 0, 0], abs=1e-12)
    # knee flexion +60°: the foot goes backward
    foot = chain.fk(_q(p, knee_flexion=60))[:3, 3]
    assert foot[0] < -0.3 and foot[2] > stand[2, 3]
    # hip flexion raises the foot forward; extension takes it back
    assert chain.fk(_q(p, hip_flexion=20))[0, 3] > 0.2
    assert chain.fk(_q(p, hip_flexion=-20))[0, 3] < -0.2
    if "ankle_dorsiflexion" in p.leg_joint_names:
        toes = chain.fk(_q(p, ankle_dorsiflexion=15))[:3, 0]
        assert toes[2] == pytest.approx(math.sin(math.radians(15)))  # toes up
    lateral = -1.0 if side == "right" else 1.0  # the leg's outward direction in y
    if "hip_abduction" in p.leg_joint_names:
        foot = chain.fk(_q(p, hip_abduction=20))[:3, 3]
        assert foot[1] * lateral == pytest.approx(leg * math.sin(math.radians(20)))
    if "hip_rotation" in p.leg_joint_names:
        toes = chain.fk(_q(p, hip_rotation=30))[:3, 0]
        assert toes[1] * lateral == pytest.approx(-math.sin(math.radians(30)))  # medial
    if "ankle_pronation" in p.leg_joint_names:
        up = chain.fk(_q(p, ankle_pronation=10))[:3, 2]
        # the sole turns to face outward: its downward normal -z points laterally
        assert -up[1] * lateral == pytest.approx(math.sin(math.radians(10)))


@pytest.mark.parametrize("name", NAMES)
def test_declared_axes_match_the_chain(name: str) -> None:
    p = load_device(name)
    for side in ("right", "left"):
        frames = p.chain(PATIENT, side=side).fk_all(np.zeros(p.n))
        for i, j in enumerate(p.joints):
            assert np.allclose(frames[i + 1][:3, 2], j.axis_world(side), atol=1e-12), j.name
    for j in p.joints:
        if j.plane in ("sagittal", "axial"):  # same world axis for both legs
            assert j.axis_world("left") == j.axis_right and j.left_axis_sign == 1.0
        else:  # abduction, rotations, pronation: mirrored
            assert j.left_axis_sign == -1.0
    planes = {j.name: j.plane for j in p.joints}
    assert planes.get("hip_flexion") == "sagittal"
    assert planes.get("hip_abduction", "frontal") == "frontal"
    assert planes.get("hip_rotation", "transverse") == "transverse"


@pytest.mark.parametrize("name", NAMES)
def test_left_leg_is_the_mirror_image(name: str) -> None:
    p = load_device(name)
    right, left = p.chain(PATIENT), p.chain(PATIENT, side="left")
    q = np.random.default_rng(1).uniform(-0.7, 0.7, (25, p.n))
    if "knee_displacement" in p.leg_joint_names:
        q = p.coupled_q(np.abs(q))
    pr = right.fk_all(q)[..., :3, 3] @ M
    assert np.allclose(pr, left.fk_all(q)[..., :3, 3], atol=1e-12)
    assert np.allclose(M @ right.fk(q)[:, :3, :3] @ M, left.fk(q)[:, :3, :3], atol=1e-12)
    # mirror-symmetric bodies need the same joint torques for the same clinical motion
    qd, qdd = np.cos(q), np.sin(2 * q)
    assert np.allclose(
        right.inverse_dynamics(q, qd, qdd), left.inverse_dynamics(q, qd, qdd), atol=1e-9
    )


@pytest.mark.parametrize("name", NAMES)
def test_chain_masses_come_from_patient_and_exo(name: str) -> None:
    p = load_device(name)
    chain = p.chain(PATIENT)
    segs = segment_parameters(1.75, 75.0, p.anthropometrics_method)
    human = sum(s.mass_kg for s in segs.values())
    assert chain.total_mass == pytest.approx(human + sum(p.exo_link_mass_kg.values()))
    heavier = p.chain({"height_m": 1.75, "mass_kg": 100.0})
    assert heavier.total_mass > chain.total_mass
    # the thigh's com (human + exo bar), in world at standing
    bodies = p.segment_bodies(PATIENT)
    th = bodies["thigh"]
    expected_z = -(th["human_mass_kg"] * th["com_m"] + th["exo_mass_kg"] * th["length_m"] / 2) / (
        th["human_mass_kg"] + th["exo_mass_kg"]
    )
    i = next(k for k, j in enumerate(p.joints) if "thigh" in j.segments)
    assert chain.com_positions(chain.qz)[i] == pytest.approx([0, 0, expected_z], abs=1e-12)
    # standing still, the leg hangs: no torque needed at the sagittal hip
    hip = p.leg_joint_names.index("hip_flexion")
    g = chain.gravity_torque(chain.qz)
    foot = bodies["foot"]
    heel = -ANKLE_FROM_HEEL_FRAC * foot["length_m"]  # x of the heel, ankle at 0
    foot_arm = (
        foot["human_mass_kg"] * (heel + foot["com_m"])
        + foot["exo_mass_kg"] * (heel + foot["length_m"] / 2)
    ) * 9.81
    assert foot_arm > 0.0
    assert g[hip] == pytest.approx(foot_arm, rel=1e-9)  # only the foot's forward com


def test_treadmill_drives_are_the_papers() -> None:
    p = load_device("treadmill-3dof")
    ankle = p.joint("ankle_dorsiflexion").actuator
    knee = p.joint("knee_flexion").actuator
    hip = p.joint("hip_flexion").actuator
    assert ankle is not None and knee is not None and hip is not None
    assert "EC 45" in ankle.motor and ankle.gear_ratio == 160
    assert ankle.rated_torque_nm == pytest.approx(0.125 * 160)  # 125 mN·m × 160 = 20 N·m
    assert ankle.peak_torque_nm == 30.0
    assert ankle.peak_torque_nm >= 15.0  # the paper's required ankle torque
    assert ankle.max_speed_rad_s >= 0.29  # a dorsiflexion in 6 s
    assert "EC 90" in knee.motor and knee.gear_ratio == 50
    assert "EC 90" in hip.motor and hip.gear_ratio == 70
    assert p.features["body_weight_support"] and p.features["treadmill"]


def test_hemiplegic_spring_and_affected_leg() -> None:
    p = load_device("hemiplegic-2dof")
    knee = p.joint("knee_flexion")
    assert knee.spring_k_nm_per_rad == 22.0 and knee.spring_rest_rad == 0.0
    assert float(knee.spring_torque_nm(0.5)) == pytest.approx(-11.0)  # restoring, toward extension
    assert p.joint("hip_flexion").spring_k_nm_per_rad == 0.0
    assert p.actuated_legs == "affected"
    assert p.actuated_joint_names("left") == ("left_hip_flexion", "left_knee_flexion")
    with pytest.raises(ValueError, match="affected_side"):
        p.actuated_joint_names("none")
    assert p.gains["double_pi"]["position_ki"] == [0.15, 0.15]
    lo, hi = p.gains["double_pi"]["kp_range"]
    assert lo <= p.gains["double_pi"]["position_kp"][0] <= hi
    # both legs of a "both" device are driven
    assert len(load_device("treadmill-3dof").actuated_joint_names()) == 6


def test_loadcarry_defaults_and_hydraulics() -> None:
    p = load_device("loadcarry-2dof")
    lengths = p.segment_lengths_m(None)
    assert (lengths["thigh"], lengths["shank"]) == (0.496, 0.396)
    hip = p.joint("hip_flexion").actuator
    assert hip is not None and hip.kind == "hydraulic"
    assert hip.peak_torque_nm >= 280.0  # the paper's hip torque with a 20 kg back load
    assert p.features["back_load_kg"] == 20.0


def test_knee_displacement_eq1() -> None:
    p = load_device("full-7dof")
    knee = np.radians(np.linspace(0, 135, 271))
    d = p.knee_displacement_m(knee)
    assert d[0] == 0.0
    assert 0.005 < d.max() < 0.010  # a few mm
    i_max = int(np.argmax(d))
    assert np.all(np.diff(d[: i_max + 1]) > 0)  # the leg lengthens with flexion ...
    assert 80 < np.degrees(knee[i_max]) < 95  # ... up to the condyle's major axis near 90°
    assert np.all(np.abs(np.diff(d, 2)) < 1e-5)  # smooth: no kinks between 0.5° samples
    rom = p.joint("knee_displacement").rom_rad
    assert rom[0] <= d.min() and d.max() <= rom[1]
    # the prismatic joint lengthens the shank: the sole drops by d when standing
    chain = p.chain(PATIENT)
    q = p.coupled_q(_q(p, knee_flexion=90))
    assert q[4] == pytest.approx(float(p.knee_displacement_m(math.pi / 2)))
    stand = p.coupled_q(np.zeros(p.n))
    assert stand[4] == 0.0
    q0 = np.zeros(p.n)
    q0[4] = 0.004
    assert chain.fk(q0)[2, 3] == pytest.approx(chain.fk(np.zeros(p.n))[2, 3] - 0.004)


def test_bad_arguments() -> None:
    p = load_device("treadmill-3dof")
    with pytest.raises(ValueError, match="side"):
        p.chain(PATIENT, side="middle")
    with pytest.raises(ValueError, match="height_m"):
        p.chain({"mass_kg": 70.0})
    with pytest.raises(ValueError, match="mass_kg"):
        p.chain({"height_m": 1.7, "mass_kg": 400.0})
    with pytest.raises(ValueError, match="no joint"):
        p.joint("elbow")
    with pytest.raises(ValueError, match="knee displacement"):
        p.knee_displacement_m(0.1)


def _about_y(profile: DeviceProfile, names: tuple[str, ...], pivot_z: float) -> float:
    """Moment of inertia of the standing leg's segments about a medio-lateral axis through
    (0, 0, pivot_z), summed by hand from the segment data (parallel-axis theorem)."""
    lengths = profile.segment_lengths_m(PATIENT)
    bodies = profile.segment_bodies(PATIENT)
    knee_z, ankle_z = -lengths["thigh"], -lengths["thigh"] - lengths["shank"]
    total = 0.0
    for name in names:
        b = bodies[name]
        length = b["length_m"]
        if name == "foot":
            heel_x = -ANKLE_FROM_HEEL_FRAC * length
            z = ankle_z - 0.5 * lengths["ankle_height"]
            human = (heel_x + b["com_m"], z)
            exo = (heel_x + 0.5 * length, z)
        else:
            top = 0.0 if name == "thigh" else knee_z
            human = (0.0, top - b["com_m"])
            exo = (0.0, top - 0.5 * length)
        for m, (x, z), i_ml in (
            (b["human_mass_kg"], human, b["inertia_kgm2"][1, 1]),
            (b["exo_mass_kg"], exo, b["exo_mass_kg"] * length**2 / 12.0),
        ):
            total += i_ml + m * (x**2 + (z - pivot_z) ** 2)
    return total


@pytest.mark.parametrize("name", NAMES)
def test_mass_matrix_matches_segment_sums(name: str) -> None:
    p = load_device(name)
    chain = p.chain(PATIENT)
    mm = chain.mass_matrix(chain.qz)
    hip, knee = p.leg_joint_names.index("hip_flexion"), p.leg_joint_names.index("knee_flexion")
    thigh = p.segment_lengths_m(PATIENT)["thigh"]
    assert mm[hip, hip] == pytest.approx(_about_y(p, ("thigh", "shank", "foot"), 0.0), rel=1e-9)
    assert mm[knee, knee] == pytest.approx(_about_y(p, ("shank", "foot"), -thigh), rel=1e-9)


@pytest.mark.parametrize(
    ("q_deg", "down_cm", "forward_cm"), [((45.0, 45.0), 78.28, 28.28), ((30.0, 30.0), 84.641, 20.0)]
)
def test_hemiplegic_default_leg_reproduces_paper_003_fk(
    q_deg: tuple[float, float], down_cm: float, forward_cm: float
) -> None:
    """Paper 003: l1 = 40, l2 = 50; θ = (π/4, −π/4) → (78.28, 28.28), (π/6, −π/6) → (84.641, 20).

    Its θ2 is the knee angle with extension positive, so θ2 = −π/4 is 45° of knee flexion here;
    its x runs down the standing leg and y forward. Our l2 is knee-to-sole (shank + ankle).
    """
    chain = load_device("hemiplegic-2dof").chain(None)
    sole = chain.fk(np.radians(q_deg))[:3, 3]
    assert sole == pytest.approx([forward_cm / 100, 0.0, -down_cm / 100], abs=5e-5)  # 0.01 cm


def test_treadmill_default_leg_matches_paper_000_closed_form() -> None:
    """Paper 000 (2-7) with the locked waist θ1 = 0: the ankle is at p_x = 410c2 + 390c23
    (along the hanging leg) and p_z − 250 = 410s2 + 390s23 (forward), mm. Its θ2 is hip
    flexion; its θ3 turns the same way, i.e. θ3 = −knee flexion."""
    p = load_device("treadmill-3dof")
    chain = p.chain(None)
    rng = np.random.default_rng(3)
    for hip, knee in rng.uniform([-0.5, 0.0], [1.5, 2.0], (10, 2)):
        s2, c2 = math.sin(hip), math.cos(hip)
        s23, c23 = math.sin(hip - knee), math.cos(hip - knee)
        ankle = chain.fk_all(np.array([hip, knee, 0.0]))[3][:3, 3] * 1000.0
        assert ankle == pytest.approx(
            [410 * s2 + 390 * s23, 0.0, -(410 * c2 + 390 * c23)], abs=1e-9
        )


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize(
    "patient", [None, {"height_m": 1.55, "mass_kg": 50.0}, {"height_m": 1.95, "mass_kg": 110.0}]
)
def test_pd_gains_give_a_well_damped_loop(name: str, patient: dict[str, float] | None) -> None:
    """Linearised at standing (gravity compensated), M·q̈ + Kd·q̇ + Kp·q = 0 with M including
    the reflected rotor inertia: stable, damped, and slow enough for a 1 kHz loop."""
    p = load_device(name)
    chain = p.chain(patient)
    act = [i for i, j in enumerate(p.joints) if j.actuated]
    arm = [p.joints[i].actuator.reflected_inertia_kgm2 for i in act]  # type: ignore[union-attr]
    mass = chain.mass_matrix(chain.qz)[np.ix_(act, act)] + np.diag(arm)
    kp, kd = np.diag(p.gains["pd"]["kp"]), np.diag(p.gains["pd"]["kd"])
    k = len(act)
    minv = np.linalg.inv(mass)
    a = np.block([[np.zeros((k, k)), np.eye(k)], [-minv @ kp, -minv @ kd]])
    ev = np.linalg.eigvals(a)
    assert np.all(ev.real < 0)
    # designed for ζ = 0.8 per joint on the reference patient; coupling and other patients'
    # inertia lower it (fixed gains: ζ ∝ 1/√I)
    assert np.min(-ev.real / np.abs(ev)) >= (0.5 if patient is None else 0.4)
    assert np.max(np.abs(ev)) * 1e-3 < 0.2
