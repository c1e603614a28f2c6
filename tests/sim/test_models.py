"""The generated models: every device × scenario steps cleanly; what the MJCF is made of."""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

import sim
from therapy.device import TAXEL_NAMES
from therapy.devices import list_devices, load_device
from therapy.friction import StribeckFriction

PATIENT = {"height_m": 1.70, "mass_kg": 70.0}
DEVICES = list_devices()


def _noisy_run(exo: sim.SimulatedExo, duration_s: float, seed: int) -> np.ndarray:
    """Random device torques (±30 % of peak, a new draw every 50 ms) on top of the patient;
    the state is sampled every 10 ms (every tick steps)."""
    rng = np.random.default_rng(seed)
    peak = exo.peak_torque_nm
    steps = int(round(duration_s / exo.dt_s))
    q = np.empty((steps // 10, len(exo.joint_names)))
    exo.start()
    for i in range(steps):
        if i % 50 == 0:
            exo.command(rng.uniform(-0.3, 0.3, peak.shape) * peak)
        if i % 10 == 0:
            q[i // 10] = exo.read().q_rad
        exo.advance()
    return q


@pytest.mark.parametrize("scenario", sim.SCENARIOS)
@pytest.mark.parametrize("device", DEVICES)
def test_every_device_and_scenario_steps_5s_cleanly(device: str, scenario: str) -> None:
    """The menagerie test: 5 s under random torque noise, no MuJoCo warning, no NaN."""
    exo = sim.SimulatedExo(
        device, PATIENT, scenario, seed=1, patient_torque_noise_nm=2.0, noise=0.001
    )
    q = _noisy_run(exo, 5.0, seed=2)
    assert exo.warnings() == {}
    assert np.all(np.isfinite(q))
    assert np.all(np.isfinite(exo.data.qpos)) and np.all(np.isfinite(exo.data.qacc))
    state = exo.read()
    assert state.plantar_n.shape == (2, len(TAXEL_NAMES))
    assert np.all(state.plantar_n >= 0.0)
    assert state.tau_patient_nm is not None and state.tau_patient_nm.shape == q.shape[1:]


def test_same_seed_same_trajectory_other_seed_differs() -> None:
    opts = {"noise": 0.002, "quantisation": True, "intent_variability_rad": 0.05}
    runs = [
        _noisy_run(sim.SimulatedExo("full-7dof", PATIENT, "treadmill", seed=s, **opts), 1.0, 3)
        for s in (5, 5, 6)
    ]
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.max(np.abs(runs[0] - runs[2])) > 1e-4


def test_quantisation_and_noise_are_what_was_asked() -> None:
    counts = 4096
    exo = sim.SimulatedExo("treadmill-3dof", PATIENT, "suspended", quantisation=counts)
    exo.set_state(np.linspace(0.05, 0.3, len(exo.joint_names)))
    q = exo.read().q_rad
    steps = q / (2 * math.pi / counts)
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    noisy = sim.SimulatedExo("treadmill-3dof", PATIENT, "suspended", noise={"q_rad": 0.01})
    samples = np.array([noisy.read().q_rad for _ in range(400)])
    assert samples.std(axis=0) == pytest.approx(np.full(samples.shape[1], 0.01), rel=0.2)


def test_mjcf_is_written_menagerie_style(tmp_path: Path) -> None:
    files = sim.write_mjcf(tmp_path, "full-7dof", PATIENT, "treadmill", back_load_kg=20.0)
    assert [f.name for f in files] == ["exo.xml", "scene.xml", "README.md"]
    scene = (tmp_path / "scene.xml").read_text()
    model = (tmp_path / "exo.xml").read_text()
    assert '<include file="exo.xml"' in scene
    assert 'class="visual"' in model and 'class="collision"' in model and 'class="taxel"' in model
    m = mujoco.MjModel.from_xml_path(str(tmp_path / "scene.xml"))
    ref = sim.SimulatedExo("full-7dof", PATIENT, "treadmill", back_load_kg=20.0).model
    assert (m.nq, m.nv, m.nu, m.nbody) == (ref.nq, ref.nv, ref.nu, ref.nbody)
    # visual geoms never collide; every taxel geom touches the belt (an explicit pair each:
    # nothing else is in the collision detection on the treadmill)
    vis = [i for i in range(m.ngeom) if m.geom(i).name.endswith("_visual")]
    assert vis and all(m.geom_contype[i] == 0 and m.geom_conaffinity[i] == 0 for i in vis)
    belt = m.geom("belt").id
    pairs = {(int(a), int(b)) for a, b in zip(m.pair_geom1, m.pair_geom2, strict=True)}
    taxels = {m.geom(f"{side}_{k}").id for side in ("left", "right") for k in TAXEL_NAMES}
    assert pairs == {(t, belt) for t in taxels}
    assert all(m.geom_contype[i] == 0 and m.geom_conaffinity[i] == 0 for i in taxels)
    # elsewhere the same with the floor
    for scenario in ("overground", "suspended", "seated"):
        other = sim.SimulatedExo("full-7dof", PATIENT, scenario).model
        floor = other.geom("floor").id
        got = {
            frozenset((int(a), int(b)))
            for a, b in zip(other.pair_geom1, other.pair_geom2, strict=True)
        }
        assert got == {
            frozenset((other.geom(f"{s}_{k}").id, floor))
            for s in ("left", "right")
            for k in TAXEL_NAMES
        }


@pytest.mark.parametrize(
    ("device", "scenario"),
    [("treadmill-3dof", "treadmill"), ("full-7dof", "overground"), ("full-7dof", "sit-to-stand")],
)
def test_taxel_pairs_match_what_collision_detection_finds(device: str, scenario: str) -> None:
    """The explicit taxel–ground pairs carry exactly the parameters MuJoCo mixes for the same
    geoms found dynamically, so the contact is the one the model had before (same step)."""
    exo = sim.SimulatedExo(device, PATIENT, scenario, visuals=False)
    m = exo.model
    dyn = mujoco.MjModel.from_xml_string(
        exo.spec.scene_xml.replace("<contact>", "<!--").replace("</contact>", "-->"),
        {
            "exo.xml": exo.spec.model_xml.replace(
                'contype="0" conaffinity="0" condim="3"', 'contype="1" conaffinity="0" condim="3"'
            ).encode()
        },
    )
    assert dyn.npair == 0 and m.npair == 12
    for model in (m, dyn):
        model.opt.timestep = exo.dt_s
    runs = []
    for model in (m, dyn):
        d = mujoco.MjData(model)
        d.qpos[:] = exo.data.qpos
        model.actuator_gainprm[:] = m.actuator_gainprm
        model.actuator_biasprm[:] = m.actuator_biasprm
        model.actuator_forcerange[:] = m.actuator_forcerange
        model.eq_data[:] = m.eq_data
        d.ctrl[:] = exo.data.ctrl
        for _ in range(500):
            mujoco.mj_step(model, d)
        assert d.ncon > 0
        runs.append((d.qpos.copy(), d.sensordata.copy()))
    np.testing.assert_allclose(runs[0][0], runs[1][0], atol=1e-9)
    np.testing.assert_allclose(runs[0][1], runs[1][1], atol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_model_mass_is_patient_plus_device(device: str) -> None:
    profile = load_device(device)
    exo_kg = 2.0 * sum(profile.exo_link_mass_kg.get(s, 0.0) for s in ("thigh", "shank", "foot"))
    exo_kg += profile.exo_link_mass_kg.get("pelvis", 0.0)
    for load in (0.0, 20.0):
        exo = sim.SimulatedExo(device, PATIENT, "overground", back_load_kg=load)
        bodies = [
            i for i in range(exo.model.nbody) if exo.model.body(i).name not in ("world", "belt")
        ]
        model_kg = float(exo.model.body_mass[bodies].sum())
        assert model_kg == pytest.approx(PATIENT["mass_kg"] + exo_kg + load, rel=1e-9)


@pytest.mark.parametrize("device", DEVICES)
def test_limits_actuators_and_armature_follow_the_profile(device: str) -> None:
    profile = load_device(device)
    # a patient with a stiff knee: 0..60 degrees
    patient = {**PATIENT, "rom_rad": {"knee_flexion": (0.0, math.radians(60.0))}}
    exo = sim.SimulatedExo(device, patient, "suspended")
    m = exo.model
    rom = profile.rom_rad(patient)
    assert rom["knee_flexion"][1] == pytest.approx(math.radians(60.0))
    for side in ("left", "right"):
        for spec in profile.joints:
            j = m.joint(f"{side}_{spec.name}")
            np.testing.assert_allclose(j.range, rom[spec.name], rtol=1e-9)
    for name in exo.actuated_joint_names:
        spec = profile.joint(name.split("_", 1)[1])
        assert spec.actuator is not None
        act = m.actuator(name)
        gear = spec.actuator.gear_ratio
        assert act.gear[0] == pytest.approx(gear)
        np.testing.assert_allclose(
            act.ctrlrange * gear, [-spec.actuator.peak_torque_nm, spec.actuator.peak_torque_nm]
        )
        dof = m.joint(name).dofadr[0]
        assert m.dof_armature[dof] == pytest.approx(spec.actuator.rotor_inertia_kgm2 * gear**2)
    assert len(exo.actuated_joint_names) == len(
        profile.actuated_joint_names(exo.spec.affected_side)
    )


def test_friction_matches_therapy_model_when_sliding() -> None:
    """MuJoCo frictionloss (Coulomb) + damping (viscous) equal therapy's Stribeck model at
    sliding speeds (the Stribeck hump is gone above a few ω_brk)."""
    device = "treadmill-3dof"
    profile = load_device(device)
    exo = sim.SimulatedExo(device, PATIENT, "suspended", intent="none")
    m, d = exo.model, exo.data
    m.opt.gravity[:] = 0.0
    for name in exo.actuated_joint_names:
        spec = profile.joint(name.split("_", 1)[1])
        model = StribeckFriction(spec.friction)
        for w in (-1.5, -0.4, 0.4, 1.5):
            mujoco.mj_resetData(m, d)
            mid = [0.5 * sum(exo.spec.joints[n].range) for n in exo.joint_names]
            exo.set_state(np.array(mid))
            dof = m.joint(name).dofadr[0]
            d.qvel[dof] = w
            mujoco.mj_forward(m, d)
            friction_mj = d.qfrc_passive[dof] + d.qfrc_constraint[dof]
            assert friction_mj == pytest.approx(-float(model.torque_nm(w)), rel=0.02), name
    # off means off
    off = sim.SimulatedExo(device, PATIENT, "suspended", friction=False)
    assert np.all(off.model.dof_frictionloss == 0.0) and np.all(off.model.dof_damping == 0.0)


def _contact_pairs(exo: sim.SimulatedExo) -> set[tuple[str, str]]:
    m, d = exo.model, exo.data
    out = set()
    for c in d.contact[: d.ncon]:
        a, b = m.geom(c.geom1).name, m.geom(c.geom2).name
        out.add((a, b) if a < b else (b, a))
    return out


@pytest.mark.parametrize("scenario", sim.SCENARIOS)
def test_scenario_setting(scenario: str) -> None:
    """Each scenario puts the patient where it says (1 s, patient holding or walking)."""
    exo = sim.SimulatedExo("full-7dof", PATIENT, scenario)
    for _ in range(1000):
        exo.advance()
    s = exo.read()
    pairs = _contact_pairs(exo)
    hip = s.q_rad[exo.joint_names.index("right_hip_flexion")]
    knee = s.q_rad[exo.joint_names.index("right_knee_flexion")]
    touching = {g for p in pairs for g in p}
    if scenario == "suspended":
        assert pairs == set() and np.all(s.grf_n == 0.0)  # legs free of any contact
    elif scenario in ("treadmill", "hemiplegic"):
        assert "belt" in touching and s.harness_n > 0.0
        belt = exo.model.joint("belt_x").dofadr[0]
        # held at speed every tick (the walker nudges it by < 0.1 % within one step)
        assert exo.data.qvel[belt] == pytest.approx(-exo.spec.belt_speed_m_s, rel=1e-3)
    elif scenario == "overground":
        assert np.all(s.grf_n > 100.0) and "floor" in touching
    elif scenario in ("seated", "sit-to-stand"):
        assert hip == pytest.approx(math.pi / 2, abs=0.05)
        assert knee == pytest.approx(math.pi / 2, abs=0.05)
        assert np.all(s.grf_n > 10.0)  # feet on the floor
        if scenario == "sit-to-stand":
            assert "chair" in touching  # sitting on it until they rise
    elif scenario == "supine":
        assert "bed" in touching and np.all(s.grf_n == 0.0)
        assert abs(hip) < 0.05 and abs(knee) < 0.05


def test_headless_model_has_the_same_dynamics() -> None:
    full = sim.SimulatedExo("full-7dof", PATIENT, "overground")
    bare = sim.SimulatedExo("full-7dof", PATIENT, "overground", visuals=False)
    assert bare.model.ngeom < full.model.ngeom
    assert all(not bare.model.geom(i).name.endswith("_visual") for i in range(bare.model.ngeom))
    np.testing.assert_array_equal(bare.model.body_mass, full.model.body_mass)
    for _ in range(300):
        full.advance()
        bare.advance()
    np.testing.assert_allclose(bare.read().q_rad, full.read().q_rad, atol=1e-12)
