"""The 3D view's kinematics and scene: the posed legs are the device profile's D-H chain, the clinical sign conventions hold, the sole heat map follows the taxels, the
ground-reaction arrow sits at the centre of pressure, and every device profile renders."""

from __future__ import annotations

import time
import zlib

import numpy as np
import pytest
import viser.transforms as vtf

from backend.services.viewer import (
    GRF_ARROW_M_PER_N,
    BodyDims,
    LegChain,
    LegPose,
    SessionViewer,
    heat_weights,
    pressure_colors,
    sole_grid_m,
    taxel_positions_m,
)
from therapy.device import TAXEL_NAMES
from therapy.devices import list_devices, load_device

PATIENT = {"height_m": 1.75, "mass_kg": 72.0}


def _leg(name: str, side: str) -> tuple[LegChain, BodyDims]:
    profile = load_device(name)
    dims = BodyDims.from_profile(profile, PATIENT)
    return LegChain(profile, PATIENT, side, hip_width_m=dims.hip_width_m), dims


@pytest.mark.parametrize("name", list_devices())
@pytest.mark.parametrize("side", ["left", "right"])
def test_segment_endpoints_are_the_profile_chain_fk(name: str, side: str) -> None:
    """On random configurations, hip, knee, ankle and sole of the drawn leg are the profile's
    D-H frames (``fk_all``: the frame of the joint named knee_flexion / ankle_dorsiflexion;
    ``fk``: the sole), shifted by one constant hip offset; each segment frame's -z runs from
    its proximal to its distal end, and the segments keep their lengths."""
    profile = load_device(name)
    names = list(profile.leg_joint_names)
    leg, dims = _leg(name, side)
    chain = profile.chain(PATIENT, side=side)
    stand = leg.pose({})
    offset = stand.hip_m - np.asarray(chain.fk_all(chain.qz))[0][:3, 3]
    assert stand.sole_m[2] == pytest.approx(0.0, abs=1e-12)  # standing on the floor
    assert (stand.hip_m[1] > 0) == (side == "left")  # world y points to the patient's left
    rng = np.random.default_rng(zlib.crc32(f"{name}-{side}".encode()))
    for _ in range(20):
        q = np.array([rng.uniform(*j.rom_rad) for j in profile.joints])
        frames = np.asarray(chain.fk_all(q))
        tool = np.asarray(chain.fk(q))
        pose = leg.pose(dict(zip(names, q, strict=True)))
        np.testing.assert_allclose(pose.hip_m, frames[0][:3, 3] + offset, atol=1e-12)
        knee = frames[names.index("knee_flexion") + 1][:3, 3]  # modified D-H: frame at joint
        np.testing.assert_allclose(pose.knee_m, knee + offset, atol=1e-12)
        if "ankle_dorsiflexion" in names:
            ankle = frames[names.index("ankle_dorsiflexion") + 1][:3, 3]
            np.testing.assert_allclose(pose.ankle_m, ankle + offset, atol=1e-12)
        np.testing.assert_allclose(pose.sole_m, tool[:3, 3] + offset, atol=1e-12)
        np.testing.assert_allclose(pose.foot_R, tool[:3, :3], atol=1e-12)
        np.testing.assert_allclose(leg.pose(q).knee_m, pose.knee_m)  # vector = mapping
        # The drawn segments: -z of each frame down the segment, lengths kept.
        np.testing.assert_allclose(
            pose.hip_m - pose.knee_m, pose.thigh_R @ [0.0, 0.0, dims.thigh_m], atol=1e-9
        )
        shank = pose.knee_m - pose.ankle_m
        np.testing.assert_allclose(np.cross(shank, pose.shank_R[:, 2]), 0.0, atol=1e-9)
        disp = float(q[names.index("knee_displacement")]) if "knee_displacement" in names else 0
        assert float(shank @ pose.shank_R[:, 2]) == pytest.approx(dims.shank_m + disp, abs=1e-9)
        np.testing.assert_allclose(
            pose.ankle_m - pose.sole_m, pose.foot_R @ [0.0, 0.0, dims.ankle_height_m], atol=1e-9
        )
        for R in (pose.thigh_R, pose.shank_R, pose.foot_R):
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) == pytest.approx(1.0)


def test_clinical_sign_conventions_and_mirror_symmetry() -> None:
    """The chain's poses read as the clinical convention says (the profile's D-H table and
    the contract agree), and the left leg is the right's mirror image."""
    legs = {s: _leg("full-7dof", s)[0] for s in ("left", "right")}
    d = _leg("full-7dof", "left")[1]

    def toe_m(p: LegPose) -> np.ndarray:
        return p.sole_m + p.foot_R @ np.array([d.foot_m - d.heel_m, 0.0, 0.0])

    stand = {s: leg.pose({}) for s, leg in legs.items()}
    for p in stand.values():
        assert np.allclose(p.foot_R, np.eye(3)) and np.allclose(p.thigh_R, np.eye(3))
    left = legs["left"]
    assert left.pose({"hip_flexion": 0.5}).knee_m[0] > 0.1  # hip flexion: knee forward (+x)
    assert left.pose({"knee_flexion": 0.8}).ankle_m[0] < -0.1  # knee flexion: ankle back
    assert toe_m(left.pose({"ankle_dorsiflexion": 0.3}))[2] > 0.05  # dorsiflexion: toes up
    mirror = np.diag([1.0, -1.0, 1.0])

    for joint in ("hip_abduction", "hip_rotation", "shank_rotation", "ankle_pronation"):
        q = {joint: 0.3, "knee_flexion": 0.4, "hip_flexion": 0.2}
        lp, rp = legs["left"].pose(q), legs["right"].pose(q)
        np.testing.assert_allclose(toe_m(rp), mirror @ toe_m(lp), atol=1e-12)
        np.testing.assert_allclose(rp.foot_R, mirror @ lp.foot_R @ mirror, atol=1e-12)
    abd = left.pose({"hip_abduction": 0.3})
    assert abd.ankle_m[1] > stand["left"].ankle_m[1] + 0.1  # abduction: away from the midline
    internal = left.pose({"hip_rotation": 0.3, "knee_flexion": 0.5})
    assert internal.ankle_m[1] > left.pose({"knee_flexion": 0.5}).ankle_m[1]  # heel out
    with pytest.raises(ValueError, match="side"):
        LegChain(load_device("full-7dof"), PATIENT, "middle", hip_width_m=0.3)
    with pytest.raises(ValueError, match="unknown leg joint"):
        left.pose({"elbow": 0.1})
    with pytest.raises(ValueError, match="height_m"):
        BodyDims.from_profile(load_device("full-7dof"), {"height_m": 3.2, "mass_kg": 70.0})


def test_sole_heat_map_follows_the_taxels() -> None:
    d = BodyDims.from_profile(load_device("full-7dof"), PATIENT)
    for side in ("left", "right"):
        grid = sole_grid_m(side, d)
        taxels = taxel_positions_m(side, d)
        w = heat_weights(grid, taxels, 0.22 * d.foot_m)
        assert np.all(w.sum(axis=1) <= 1.0 + 1e-12) and np.all(w >= 0)
        heel_only = np.zeros(len(TAXEL_NAMES))
        heel_only[TAXEL_NAMES.index("heel")] = 300.0
        p = w @ heel_only
        near_heel = grid[:, 0] < taxels[TAXEL_NAMES.index("heel"), 0] + 0.02
        near_toes = grid[:, 0] > taxels[TAXEL_NAMES.index("hallux"), 0] - 0.02
        assert p[near_heel].mean() > 10 * p[near_toes].mean()
        # met1 (big toe side) is medial: toward the midline, i.e. -y on the left foot.
        assert (taxels[TAXEL_NAMES.index("met1"), 1] < 0) == (side == "left")
    colors = pressure_colors(np.array([0.0, 125.0, 250.0, 1e6]), 250.0)
    assert colors[0, 2] > colors[0, 0] and colors[-2, 0] > colors[-2, 2]  # blue low, red high
    np.testing.assert_array_equal(colors[-1], colors[-2])  # clipped at full scale


def test_the_view_draws_the_taxels_where_the_simulator_senses() -> None:
    """One layout for physics and picture: the simulated foot's touch sensors, as fractions of
    its length (from the ankle) and width, are where the 3D view puts its heat-map points (each
    body scales them by its own foot)."""
    import sim

    spec = sim.build_spec("full-7dof", PATIENT, "suspended")
    d = BodyDims.from_profile(load_device("full-7dof"), PATIENT)
    for side in ("left", "right"):
        sensed = np.asarray(spec.legs[side].taxel_foot_m)
        sensed_frac = sensed / np.array([spec.foot_length_m, spec.foot_width_m])
        view = taxel_positions_m(side, d)[:, :2]
        view_frac = view / np.array([d.foot_m, d.foot_width_m])
        np.testing.assert_allclose(view_frac, sensed_frac, atol=1e-12)
        heel, hallux = TAXEL_NAMES.index("heel"), TAXEL_NAMES.index("hallux")
        assert sensed[heel, 0] < 0 < sensed[hallux, 0]  # the heel behind the ankle, toes ahead


def _row(channels: tuple[str, ...], values: dict[str, float]) -> np.ndarray:
    row = np.zeros(len(channels))
    for k, v in values.items():
        row[channels.index(k)] = v
    return row


def _channels(profile_name: str) -> tuple[str, ...]:
    p = load_device(profile_name)
    cols = ["t_s"]
    for prefix in ("q_rad", "q_ref_rad", "tau_device_nm"):
        cols += [f"{prefix}.{j}" for j in p.device_joint_names()]
    for s in ("left", "right"):
        cols += [f"plantar_n.{s}.{t}" for t in TAXEL_NAMES]
        cols += [f"grf_n.{s}", f"cop_m.{s}.x", f"cop_m.{s}.y"]
    return (*cols, "harness_n")


@pytest.mark.parametrize("name", list_devices())
def test_every_device_profile_renders_posed_from_telemetry(name: str) -> None:
    ch = _channels(name)
    viewer = SessionViewer(channels=ch, device=name, height_m=1.75, mass_kg=72.0)
    try:
        assert viewer.server.get_host() == "127.0.0.1"
        values = {
            "q_rad.left_hip_flexion": 0.4,
            "q_ref_rad.left_hip_flexion": 0.5,
            "q_rad.left_knee_flexion": 0.6,
            "grf_n.right": 600.0,
            "cop_m.right.x": 0.08,
            "cop_m.right.y": -0.01,
            "plantar_n.right.heel": 250.0,
            "harness_n": 200.0,
        }
        row = _row(ch, values)
        viewer.update(row)
        deadline = time.monotonic() + 5.0
        while viewer.frames_rendered < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert viewer.frames_rendered >= 1
        poses, ghosts = viewer.pose_of(row), viewer.pose_of(row, reference=True)
        # The ghost is the reference pose: a different hip angle, the same knee.
        assert poses["left"].knee_m[0] < ghosts["left"].knee_m[0]
        # What the scene shows (a kinematic tree: hip → knee → ankle) is that pose.
        frames = viewer.legs["left"].frames
        R_thigh = vtf.SO3(np.asarray(frames["thigh"].wxyz)).as_matrix()
        knee = np.asarray(frames["thigh"].position) + R_thigh @ np.asarray(frames["shank"].position)
        np.testing.assert_allclose(knee, poses["left"].knee_m, atol=1e-6)
        R_shank = R_thigh @ vtf.SO3(np.asarray(frames["shank"].wxyz)).as_matrix()
        np.testing.assert_allclose(R_shank, poses["left"].shank_R, atol=1e-6)
        ankle = knee + R_shank @ np.asarray(frames["foot"].position)
        np.testing.assert_allclose(ankle, poses["left"].ankle_m, atol=1e-5)
        R_foot = R_shank @ vtf.SO3(np.asarray(frames["foot"].wxyz)).as_matrix()
        np.testing.assert_allclose(R_foot, poses["left"].foot_R, atol=1e-6)
        sole = ankle + R_foot @ np.asarray(frames["sole"].position)
        np.testing.assert_allclose(sole, poses["left"].sole_m, atol=1e-5)
        # ...and that pose is the chain's: the same telemetry through the profile's FK.
        chain = load_device(name).chain({"height_m": 1.75, "mass_kg": 72.0}, side="left")
        q_left = [row[ch.index(f"q_rad.left_{j}")] for j in chain.joint_names]
        hip_to_sole = np.asarray(chain.fk(q_left))[:3, 3] - np.asarray(chain.base)[:3, 3]
        np.testing.assert_allclose(sole - poses["left"].hip_m, hip_to_sole, atol=1e-5)
        # The right foot's arrow starts at its centre of pressure and scales with the force.
        r = poses["right"]
        cop = r.sole_m + r.foot_R @ np.array([0.08, -0.01, 0.0])
        arrow = np.asarray(viewer.grf_arrows["right"].points)[0]
        np.testing.assert_allclose(arrow[0], cop, atol=1e-5)
        assert arrow[1][2] - arrow[0][2] == pytest.approx(600.0 * GRF_ARROW_M_PER_N, rel=1e-5)
        assert np.asarray(viewer.heat["right"].colors)[:, 0].max() > 200  # the heel is hot
        assert viewer.harness_label.text == "harness 200 N"
        for preset in ("side", "front", "feet"):
            pos, look = viewer.camera_preset(preset)
            assert np.linalg.norm(pos - look) > 0.5
    finally:
        viewer.close()


def test_viewer_refuses_bad_setup() -> None:
    with pytest.raises(ValueError, match="loopback"):
        SessionViewer(channels=_channels("treadmill-3dof"), host="0.0.0.0")
    with pytest.raises(ValueError, match="nothing to pose"):
        SessionViewer(channels=("t_s", "grf_n.left"))
    with pytest.raises(ValueError, match="fps_hz"):
        SessionViewer(channels=_channels("treadmill-3dof"), fps_hz=10.0)


class _EndingSubscription:
    """Two telemetry batches, then the session ends."""

    def __init__(self, channels: tuple[str, ...]) -> None:
        self.channels = channels
        self.batches = [np.zeros((2, len(channels))), np.ones((2, len(channels))) * 0.1]
        self.closed_called = False

    @property
    def closed(self) -> bool:
        return not self.batches

    def get(self, timeout_s: float) -> object | None:
        if not self.batches:
            time.sleep(min(timeout_s, 0.01))
            return None
        values = self.batches.pop(0)

        class B:
            pass

        b = B()
        b.values = values  # type: ignore[attr-defined]
        b.wall_s = np.zeros(len(values))  # type: ignore[attr-defined]
        return b

    def close(self) -> None:
        self.closed_called = True


def test_viewer_manager_feeds_then_frees_the_view_after_the_session() -> None:
    from backend.services.viewer import ViewerManager

    manager = ViewerManager(linger_s=0.2)
    sub = _EndingSubscription(_channels("treadmill-3dof"))
    viewer = manager.ensure(7, lambda: sub, device="treadmill-3dof", height_m=1.7, mass_kg=70.0)
    assert manager.ensure(7, lambda: sub, device=None, height_m=1.7, mass_kg=70.0) is viewer
    deadline = time.monotonic() + 10.0
    while manager.get(7) is not None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert manager.get(7) is None  # closed and removed once the session ended + linger
    assert sub.closed_called
    assert viewer._latest is not None and viewer._latest[1] == pytest.approx(0.1)
    manager.close()
    with pytest.raises(RuntimeError, match="shut down"):
        manager.ensure(8, lambda: sub, device=None, height_m=1.7, mass_kg=70.0)
