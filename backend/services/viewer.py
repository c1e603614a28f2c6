"""Live 3D view of a therapy session (viser), bound to loopback, reached only through the
backend's authenticated reverse proxy (``backend/api/routes/viewer.py``).

One :class:`SessionViewer` per live session: a viser server on ``127.0.0.1:<free port>`` with
the patient's legs and the exoskeleton posed from telemetry, a translucent ghost of the
reference pose, a pressure heat map on each sole from the plantar taxels, ground-reaction
arrows at the centre of pressure and its trace, the harness force, and camera presets.

The legs are posed by the device profile's own D-H chain (``profile.chain(patient, side)``,
see :class:`LegChain`) from the telemetry's clinical joint coordinates (hip flexion, knee
flexion, ankle dorsiflexion positive, 0 = standing; world x forward, y left, z up): the same
geometry as the dynamics and the simulation. A recording without a profile is drawn with
``DEFAULT_VIEW_PROFILE``, whose leg has every joint of the contract; joints the telemetry lacks
stay at 0.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import viser
import viser.transforms as vtf
from numpy.typing import NDArray

from therapy.anthropometrics import ANKLE_FROM_HEEL_FRAC
from therapy.device import FOOT_NAMES, TAXEL_LAYOUT_FRAC, TAXEL_NAMES
from therapy.devices import DeviceProfile, load_device

FloatArray = NDArray[np.float64]
SIDES: tuple[str, str] = FOOT_NAMES  # ("left", "right")

#: Pose updates per second of the 3D view (a smooth view needs >= 30 Hz); each update makes
#: every connected browser render a frame, so no faster than needed.
DEFAULT_FPS_HZ = 36.0  # a margin over 30 Hz on a busy host
GRF_ARROW_M_PER_N = 0.6 / 1000.0  # 1000 N draws a 0.6 m arrow
HARNESS_ARROW_M_PER_N = 0.5 / 500.0
COP_TRACE_LEN = 120
MIN_CONTACT_N = 20.0  # below this the CoP is noise: not traced


#: The profile that draws a recording without one (``exo replay`` of a folder): its leg has
#: every joint of the telemetry contract.
DEFAULT_VIEW_PROFILE = "full-7dof"


@dataclass(frozen=True)
class BodyDims:
    """Sizes of the drawn segments: the device's link lengths for this patient (the lengths
    its chain is built from) and, for what a chain does not hold, Winter's ratios of body
    height (hip and foot width)."""

    thigh_m: float
    shank_m: float
    foot_m: float
    heel_m: float  # ankle to back of the heel, along the sole
    ankle_height_m: float
    hip_width_m: float
    foot_width_m: float

    @classmethod
    def from_profile(cls, profile: DeviceProfile, patient: Mapping[str, Any]) -> BodyDims:
        """``profile.segment_lengths_m(patient)``; ValueError for an implausible patient."""
        seg = profile.segment_lengths_m(patient)
        height_m = float(patient["height_m"])
        return cls(
            thigh_m=float(seg["thigh"]),
            shank_m=float(seg["shank"]),
            foot_m=float(seg["foot"]),
            heel_m=ANKLE_FROM_HEEL_FRAC * float(seg["foot"]),
            ankle_height_m=float(seg["ankle_height"]),
            hip_width_m=0.191 * height_m,
            foot_width_m=0.055 * height_m,
        )


@dataclass(frozen=True)
class LegPose:
    """World poses of one leg's segment frames. Each frame's -z runs down the segment (thigh,
    shank); the foot frame sits at the ankle's projection on the sole, x toward the toes."""

    hip_m: FloatArray
    knee_m: FloatArray
    ankle_m: FloatArray
    sole_m: FloatArray
    thigh_R: FloatArray
    shank_R: FloatArray
    foot_R: FloatArray


class LegChain:
    """One leg of the view, posed by its device profile's D-H chain
    (``profile.chain(patient, side).fk_all(q)``): the one geometry of the legs, shared with the
    dynamics and the simulation.

    Each body segment rides on the link that carries it (``JointSpec.segments``): its rotation
    is that link frame's rotation relative to the standing pose, so standing, every segment
    frame has the world axes. The knee (ankle) is the origin of the first joint's frame after
    the thigh's (shank's) link: a modified-D-H frame sits on its joint's axis. A foot carried
    by the shank's link (no ankle joint) has its ankle ``ankle_height`` above the sole. The
    sole is the chain's tool frame. The hip stands ``hip_width_m / 2`` to the side and as high
    as the standing leg is long, so that the standing sole touches the floor (z = 0).
    """

    def __init__(
        self,
        profile: DeviceProfile,
        patient: Mapping[str, Any],
        side: str,
        *,
        hip_width_m: float,
    ) -> None:
        if side not in SIDES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        chain = profile.chain(patient, side=side)
        if chain.convention != "modified":
            raise ValueError(
                f"device {profile.name!r}: the view reads joint positions off modified-D-H "
                f"frames, the chain is {chain.convention!r}"
            )
        carrier: dict[str, int] = {}  # segment -> fk_all index of the link frame carrying it
        for segment in ("thigh", "shank", "foot"):
            links = [i for i, j in enumerate(profile.joints) if segment in j.segments]
            if not links:
                raise ValueError(f"device {profile.name!r} has no link carrying the {segment}")
            carrier[segment] = links[0] + 1
        if carrier["shank"] >= chain.n + 1 or carrier["thigh"] >= carrier["shank"]:
            raise ValueError(f"device {profile.name!r}: the shank must ride after the thigh")
        self.chain = chain
        self.joint_names: tuple[str, ...] = chain.joint_names
        self._knee_frame = carrier["thigh"] + 1
        self._ankle_frame = carrier["shank"] + 1 if carrier["foot"] > carrier["shank"] else None
        self._thigh_frame, self._shank_frame = carrier["thigh"], carrier["shank"]
        self.ankle_height_m = float(profile.segment_lengths_m(patient)["ankle_height"])
        stand = chain.fk_all(chain.qz)
        self._thigh_rest_T = stand[self._thigh_frame][:3, :3].T.copy()
        self._shank_rest_T = stand[self._shank_frame][:3, :3].T.copy()
        sole_stand = (stand[-1] @ chain.tool)[:3, 3]
        base = stand[0][:3, 3]
        m = 1.0 if side == "left" else -1.0
        hip = np.array([0.0, m * hip_width_m / 2.0, base[2] - sole_stand[2]])
        self._offset_m = hip - base

    def q_vector(self, q_rad: Mapping[str, float]) -> FloatArray:
        """Joint values in chain order from a mapping by leg joint name (missing = 0)."""
        q = np.zeros(self.chain.n)
        for name, value in q_rad.items():
            if name not in self.joint_names:
                raise ValueError(
                    f"unknown leg joint {name!r}; the chain has {', '.join(self.joint_names)}"
                )
            q[self.joint_names.index(name)] = value
        return q

    def pose(self, q: FloatArray | Mapping[str, float]) -> LegPose:
        """World poses of the segments at ``q`` (chain order, rad / m; or a mapping by name)."""
        qv = self.q_vector(q) if isinstance(q, Mapping) else np.asarray(q, dtype=np.float64)
        frames = self.chain.fk_all(qv)
        tool = frames[-1] @ self.chain.tool
        off = self._offset_m
        foot_R = tool[:3, :3]
        sole = tool[:3, 3] + off
        if self._ankle_frame is None:
            ankle = sole + foot_R[:, 2] * self.ankle_height_m
        else:
            ankle = frames[self._ankle_frame][:3, 3] + off
        return LegPose(
            hip_m=frames[0][:3, 3] + off,
            knee_m=frames[self._knee_frame][:3, 3] + off,
            ankle_m=ankle,
            sole_m=sole,
            thigh_R=frames[self._thigh_frame][:3, :3] @ self._thigh_rest_T,
            shank_R=frames[self._shank_frame][:3, :3] @ self._shank_rest_T,
            foot_R=foot_R,
        )


def taxel_positions_m(side: str, dims: BodyDims) -> FloatArray:
    """Taxel centres in the foot frame (origin at the ankle, x toward the toes, y left), order
    of TAXEL_NAMES: the simulator's sensor layout (`therapy.device.TAXEL_LAYOUT_FRAC`)."""
    medial = -1.0 if side == "left" else 1.0  # the left foot's medial edge is on its right (-y)
    L, w = dims.foot_m, dims.foot_width_m
    return np.array(
        [
            [TAXEL_LAYOUT_FRAC[name][0] * L, medial * TAXEL_LAYOUT_FRAC[name][1] * w, 0.0]
            for name in TAXEL_NAMES
        ]
    )


def sole_grid_m(side: str, dims: BodyDims, nx: int = 22, ny: int = 9) -> FloatArray:
    """Points of the sole heat map in the foot frame: a foot-shaped grid (tapered heel)."""
    xs = np.linspace(-dims.heel_m, dims.foot_m - dims.heel_m, nx)
    pts = []
    for x in xs:
        frac = (x + dims.heel_m) / dims.foot_m
        half_w = dims.foot_width_m / 2.0 * (0.65 + 0.35 * min(1.0, frac / 0.6))
        for y in np.linspace(-half_w, half_w, ny):
            pts.append((x, y, 0.004))
    return np.array(pts)


def heat_weights(grid_m: FloatArray, taxels_m: FloatArray, sigma_m: float) -> FloatArray:
    """Gaussian interpolation weights (grid points × taxels); rows sum to ≤ 1 so a point far
    from every taxel fades to 0 instead of copying the nearest taxel."""
    d2 = ((grid_m[:, None, :2] - taxels_m[None, :, :2]) ** 2).sum(axis=2)
    w = np.exp(-d2 / (2.0 * sigma_m**2))
    return w / np.maximum(w.sum(axis=1, keepdims=True), 1.0)


_CMAP_STOPS = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
_CMAP_RGB = np.array(
    [[40, 60, 140], [30, 150, 200], [90, 200, 90], [250, 210, 40], [220, 40, 30]], dtype=float
)


def pressure_colors(values: FloatArray, full_scale: float) -> NDArray[np.uint8]:
    """Blue → red colour map of ``values / full_scale`` clipped to [0, 1]."""
    x = np.clip(values / max(full_scale, 1e-9), 0.0, 1.0)
    rgb = np.stack([np.interp(x, _CMAP_STOPS, _CMAP_RGB[:, k]) for k in range(3)], axis=-1)
    return rgb.astype(np.uint8)


def _wxyz(R: FloatArray) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method, plain floats: the
    view converts a few dozen per frame)."""
    m00, m01, m02 = float(R[0, 0]), float(R[0, 1]), float(R[0, 2])
    m10, m11, m12 = float(R[1, 0]), float(R[1, 1]), float(R[1, 2])
    m20, m21, m22 = float(R[2, 0]), float(R[2, 1]), float(R[2, 2])
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * (tr + 1.0) ** 0.5
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * (1.0 + m00 - m11 - m22) ** 0.5
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 > m22:
        s = 2.0 * (1.0 + m11 - m00 - m22) ** 0.5
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * (1.0 + m22 - m00 - m11) ** 0.5
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    n = (q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2) ** 0.5
    sign = 1.0 if q[0] >= 0.0 else -1.0
    return (sign * q[0] / n, sign * q[1] / n, sign * q[2] / n, sign * q[3] / n)


def _rounded(v: FloatArray) -> tuple[float, float, float]:
    """A position to µm: a joint that does not move leaves its frame unsent."""
    return (round(float(v[0]), 6), round(float(v[1]), 6), round(float(v[2]), 6))


class _SegmentSet:
    """One leg (actual pose or ghost) as a kinematic tree: thigh at the hip, shank at the knee,
    foot at the ankle, the sole below it. Only the joints' rotations change per frame (and the
    knee-displacement length), so a frame costs three rotations per leg."""

    def __init__(
        self,
        scene: Any,
        root: str,
        dims: BodyDims,
        *,
        rest: LegPose,
        color: tuple[int, int, int],
        opacity: float | None,
        with_exo: bool,
        actuated: Sequence[str],
        side: str,
    ) -> None:
        self.dims = dims
        thigh, shank, foot = f"{root}/thigh", f"{root}/thigh/shank", f"{root}/thigh/shank/foot"
        self.sole_path = f"{foot}/sole"
        self.frames = {
            key: scene.add_frame(path, show_axes=False)
            for key, path in (
                ("thigh", thigh),
                ("shank", shank),
                ("foot", foot),
                ("sole", self.sole_path),
            )
        }
        self._last: dict[str, tuple[float, ...]] = {}
        self.set_pose(rest)
        r_thigh, r_shank = 0.075 * dims.thigh_m / 0.42, 0.05 * dims.shank_m / 0.42
        scene.add_cylinder(
            f"{thigh}/limb",
            radius=r_thigh,
            height=dims.thigh_m,
            color=color,
            opacity=opacity,
            position=(0.0, 0.0, -dims.thigh_m / 2),
        )
        scene.add_cylinder(
            f"{shank}/limb",
            radius=r_shank,
            height=dims.shank_m,
            color=color,
            opacity=opacity,
            position=(0.0, 0.0, -dims.shank_m / 2),
        )
        scene.add_box(
            f"{self.sole_path}/limb",
            dimensions=(dims.foot_m, dims.foot_width_m, dims.ankle_height_m * 0.8),
            color=color,
            opacity=0.2 if opacity is None else opacity * 0.45,
            position=(dims.foot_m / 2 - dims.heel_m, 0.0, dims.ankle_height_m * 0.45),
        )
        self.actuators: dict[str, Any] = {}
        self._actuator_color: dict[str, tuple[int, int, int]] = {}
        if not with_exo:
            return
        m = 1.0 if side == "left" else -1.0
        steel = (150, 160, 175)
        # Exoskeleton: lateral uprights along thigh and shank, a foot plate, and an actuator
        # disc at each actuated sagittal joint (coloured by its torque load while running).
        for seg, L, r in ((thigh, dims.thigh_m, r_thigh), (shank, dims.shank_m, r_shank)):
            scene.add_box(
                f"{seg}/exo_bar",
                dimensions=(0.025, 0.012, L * 0.9),
                color=steel,
                position=(0.0, m * (r + 0.02), -L / 2),
            )
        scene.add_box(
            f"{self.sole_path}/exo_plate",
            dimensions=(dims.foot_m * 1.02, dims.foot_width_m * 1.1, 0.006),
            color=steel,
            position=(dims.foot_m / 2 - dims.heel_m, 0.0, 0.0),
        )
        disc_y = {"hip": m * (r_thigh + 0.03), "knee": m * (r_thigh + 0.03)}
        disc_y["ankle"] = m * (r_shank + 0.03)
        spin_y = vtf.SO3.from_x_radians(np.pi / 2).wxyz
        for joint, seg in (
            ("hip_flexion", thigh),
            ("knee_flexion", shank),
            ("ankle_dorsiflexion", foot),
        ):
            if joint not in actuated:
                continue
            key = joint.split("_")[0]
            self.actuators[joint] = scene.add_cylinder(
                f"{seg}/actuator_{key}",
                radius=0.045,
                height=0.03,
                color=(60, 70, 90),
                wxyz=spin_y,
                position=(0.0, disc_y[key], 0.0),
            )

    def _set(self, key: str, attr: str, value: tuple[float, ...]) -> None:
        # viser compares with allclose on every assignment; skipping equal values is cheaper.
        if self._last.get(key + attr) != value:
            self._last[key + attr] = value
            setattr(self.frames[key], attr, value)

    def set_pose(self, pose: LegPose) -> None:
        """Each frame relative to its parent: hip → knee → ankle → sole, from the chain's pose."""
        self._set("thigh", "position", _rounded(pose.hip_m))
        self._set("thigh", "wxyz", _wxyz(pose.thigh_R))
        self._set("shank", "position", _rounded(pose.thigh_R.T @ (pose.knee_m - pose.hip_m)))
        self._set("shank", "wxyz", _wxyz(pose.thigh_R.T @ pose.shank_R))
        self._set("foot", "position", _rounded(pose.shank_R.T @ (pose.ankle_m - pose.knee_m)))
        self._set("foot", "wxyz", _wxyz(pose.shank_R.T @ pose.foot_R))
        self._set("sole", "position", _rounded(pose.foot_R.T @ (pose.sole_m - pose.ankle_m)))

    def set_actuator_color(self, joint: str, rgb: tuple[int, int, int]) -> None:
        if self._actuator_color.get(joint) != rgb:
            self._actuator_color[joint] = rgb
            self.actuators[joint].color = rgb


class _Channels:
    """Column indices of the telemetry channels the view needs."""

    def __init__(self, channels: Sequence[str]) -> None:
        index = {c: i for i, c in enumerate(channels)}
        self.joints: dict[str, list[str]] = {side: [] for side in SIDES}
        for c in channels:
            if c.startswith("q_rad."):
                joint = c[len("q_rad.") :]
                side, _, leg_joint = joint.partition("_")
                if side in SIDES:
                    self.joints[side].append(leg_joint)

        def idx(name: str) -> int:
            return index.get(name, -1)

        self.q = {s: [idx(f"q_rad.{s}_{j}") for j in self.joints[s]] for s in SIDES}
        self.q_ref = {s: [idx(f"q_ref_rad.{s}_{j}") for j in self.joints[s]] for s in SIDES}
        self.tau = {s: {j: idx(f"tau_device_nm.{s}_{j}") for j in self.joints[s]} for s in SIDES}
        self.taxels = {s: [idx(f"plantar_n.{s}.{t}") for t in TAXEL_NAMES] for s in SIDES}
        self.grf = {s: idx(f"grf_n.{s}") for s in SIDES}
        self.cop = {s: (idx(f"cop_m.{s}.x"), idx(f"cop_m.{s}.y")) for s in SIDES}
        self.harness = idx("harness_n")
        self.t = idx("t_s")


def _pick(row: FloatArray, i: int) -> float:
    return float(row[i]) if i >= 0 else 0.0


class SessionViewer:
    """A viser scene of one live session. ``update(row)`` stores the newest telemetry row (any
    thread, cheap); a render thread poses the scene at ``fps_hz`` from the newest row."""

    def __init__(
        self,
        *,
        channels: Sequence[str],
        device: str | None = None,
        height_m: float = 1.70,
        mass_kg: float = 70.0,
        affected_side: str = "right",
        label: str = "ExoClinic",
        fps_hz: float = DEFAULT_FPS_HZ,
        host: str = "127.0.0.1",
    ) -> None:
        if host not in ("127.0.0.1", "::1", "localhost"):
            raise ValueError(f"host must be a loopback address (the viewer is proxied), got {host}")
        if fps_hz < 30.0:
            raise ValueError(f"fps_hz must be >= 30, got {fps_hz}")
        self.ch = _Channels(channels)
        if not any(self.ch.joints.values()):
            raise ValueError("channels has no q_rad.<side>_<joint> column: nothing to pose")
        actuated_joints: Sequence[str] | None = None
        self._rated: dict[str, float] = {}
        # ValueError for an unknown profile or an implausible patient.
        profile = load_device(DEFAULT_VIEW_PROFILE if device is None else device)
        patient = {"height_m": height_m, "mass_kg": mass_kg}
        self.dims = BodyDims.from_profile(profile, patient)
        self.leg_chains = {
            side: LegChain(profile, patient, side, hip_width_m=self.dims.hip_width_m)
            for side in SIDES
        }
        self.hip_height_m = float(self.leg_chains["left"].pose({}).hip_m[2])
        # Telemetry column of each chain joint (-1: not recorded, drawn at 0).
        self._q_cols: dict[str, dict[str, list[int]]] = {"q": {}, "q_ref": {}}
        for side in SIDES:
            names = self.leg_chains[side].joint_names
            unknown = [j for j in self.ch.joints[side] if j not in names]
            if unknown:
                raise ValueError(
                    f"channels name {side} joint(s) {unknown} that device {profile.name!r} "
                    f"lacks; it has {', '.join(names)}"
                )
            for key, cols in (("q", self.ch.q), ("q_ref", self.ch.q_ref)):
                by_joint = dict(zip(self.ch.joints[side], cols[side], strict=True))
                self._q_cols[key][side] = [by_joint.get(j, -1) for j in names]
        if device is not None:
            side = affected_side if affected_side in SIDES else "right"
            actuated_joints = profile.actuated_joint_names(side)
            for j in profile.joints:
                if j.actuator is not None:
                    for s in SIDES:
                        self._rated[f"{s}_{j.name}"] = float(j.actuator.rated_torque_nm)
        self.fps_hz = fps_hz
        self._latest: FloatArray | None = None
        self._latest_seq = 0
        self._rendered_seq = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.frames_rendered = 0
        self.render_times_s: deque[float] = deque(maxlen=256)
        self.server = viser.ViserServer(host=host, port=0, label=label, verbose=False)
        self.server.gui.configure_theme(
            control_layout="floating",
            control_width="small",
            show_logo=False,
            show_share_button=False,
        )
        self._build_scene(actuated_joints)
        self._thread = threading.Thread(target=self._render_loop, name="viewer", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    # -- scene ------------------------------------------------------------------------------
    def _build_scene(self, actuated_joints: Sequence[str] | None) -> None:
        scene, d = self.server.scene, self.dims
        scene.set_up_direction("+z")
        # Plain lights, no shadows, no environment map: cheap enough for software WebGL (a
        # clinic PC without a GPU, the CI machine), and the view stays readable.
        scene.configure_environment_map(None)
        scene.configure_default_lights(True, cast_shadow=False)
        scene.add_grid("/floor", width=3.0, height=2.0, cell_size=0.25, position=(0.3, 0.0, 0.0))
        scene.add_box(
            "/pelvis",
            dimensions=(0.16, d.hip_width_m + 0.1, 0.12),
            color=(120, 130, 150),
            position=(0.0, 0.0, self.hip_height_m + 0.05),
        )
        self.legs: dict[str, _SegmentSet] = {}
        self.ghosts: dict[str, _SegmentSet] = {}
        self.heat: dict[str, Any] = {}
        self.heat_w: dict[str, FloatArray] = {}
        self.grf_arrows: dict[str, Any] = {}
        self.cop_trace: dict[str, Any] = {}
        self._trace: dict[str, deque[FloatArray]] = {}
        self._last_taxels: dict[str, bytes] = {}
        for side in SIDES:
            joints = self.ch.joints[side]
            act = [j for j in joints if actuated_joints is None or f"{side}_{j}" in actuated_joints]
            rest = self.leg_chains[side].pose({})
            self.legs[side] = _SegmentSet(
                scene,
                f"/{side}",
                d,
                rest=rest,
                color=(225, 185, 150),
                opacity=0.7,  # see-through so the ground-reaction arrows inside stay visible
                with_exo=True,
                actuated=act,
                side=side,
            )
            self.ghosts[side] = _SegmentSet(
                scene,
                f"/ghost_{side}",
                d,
                rest=rest,
                color=(80, 200, 255),
                opacity=0.28,
                with_exo=False,
                actuated=(),
                side=side,
            )
            grid = sole_grid_m(side, d)
            self.heat_w[side] = heat_weights(grid, taxel_positions_m(side, d), 0.22 * d.foot_m)
            self.heat[side] = scene.add_point_cloud(
                f"{self.legs[side].sole_path}/heatmap",
                points=grid.astype(np.float32),
                colors=pressure_colors(np.zeros(len(grid)), 1.0),
                point_size=0.011,
                point_shape="square",
            )
            self.grf_arrows[side] = scene.add_arrows(
                f"/grf_{side}",
                points=np.zeros((1, 2, 3), dtype=np.float32),
                colors=(240, 90, 40),
                shaft_radius=0.012,
                head_radius=0.028,
                head_length=0.04,
            )
            self._trace[side] = deque(maxlen=COP_TRACE_LEN)
            self.cop_trace[side] = scene.add_point_cloud(
                f"/cop_trace_{side}",
                points=np.zeros((1, 3), dtype=np.float32),
                colors=(250, 230, 60),
                point_size=0.008,
                point_shape="circle",
            )
        top = np.array([0.0, 0.0, self.hip_height_m + 0.12])
        self._harness_base = top
        self.harness_arrow = scene.add_arrows(
            "/harness",
            points=np.array([[top, top]], dtype=np.float32),
            colors=(120, 220, 120),
            shaft_radius=0.01,
            head_radius=0.025,
            head_length=0.05,
        )
        self.harness_label = scene.add_label(
            "/harness_label", text="harness 0 N", position=top + np.array([0.0, 0.0, 0.3])
        )
        self.server.initial_camera.position = self.camera_preset("side")[0]
        self.server.initial_camera.look_at = self.camera_preset("side")[1]
        with self.server.gui.add_folder("Camera"):
            for name in ("side", "front", "feet"):
                button = self.server.gui.add_button(f"{name.capitalize()} view")
                button.on_click(self._camera_cb(name))
        with self.server.gui.add_folder("Legend", expand_by_default=False):
            self.server.gui.add_markdown(
                "Solid: measured pose. Blue ghost: reference. Soles: plantar pressure "
                "(blue low → red high). Orange arrows: ground reaction at the centre of "
                "pressure (yellow trace). Green: harness force."
            )
        # A neutral pose before the first sample arrives.
        self._pose(np.zeros(max(1, self._ncols())))

    def _ncols(self) -> int:
        idx = [
            *(i for s in SIDES for i in self.ch.q[s]),
            *(i for s in SIDES for i in self.ch.q_ref[s]),
            *(i for s in SIDES for i in self.ch.taxels[s]),
            self.ch.harness,
            self.ch.t,
        ]
        return max(idx) + 1

    def camera_preset(self, name: str) -> tuple[FloatArray, FloatArray]:
        """(camera position, look-at) of a named preset: ``side``, ``front`` or ``feet``."""
        h = self.hip_height_m
        centre = np.array([0.1, 0.0, h * 0.55])
        presets = {
            "side": (np.array([0.1, 1.45, h * 0.6]), centre),  # from the patient's left
            "front": (np.array([1.45, 0.0, h * 0.65]), centre),
            "feet": (np.array([0.75, 0.35, 0.85]), np.array([0.0, 0.0, 0.0])),
        }
        if name not in presets:
            raise ValueError(f"camera preset must be one of {sorted(presets)}, got {name!r}")
        return presets[name]

    def _camera_cb(self, name: str) -> Callable[[Any], None]:
        def cb(event: Any) -> None:
            pos, look = self.camera_preset(name)
            clients = [event.client] if event.client is not None else []
            for client in clients or list(self.server.get_clients().values()):
                with client.atomic():
                    client.camera.position = pos
                    client.camera.look_at = look

        return cb

    # -- updates ----------------------------------------------------------------------------
    def update(self, row: FloatArray) -> None:
        """Store the newest telemetry row (columns in ``channels`` order)."""
        with self._lock:
            self._latest = np.asarray(row, dtype=np.float64)
            self._latest_seq += 1

    def _render_loop(self) -> None:
        period = 1.0 / self.fps_hz
        next_t = time.perf_counter()
        while not self._stop.is_set():
            with self._lock:
                row, seq = self._latest, self._latest_seq
            if row is not None and seq != self._rendered_seq:
                t0 = time.perf_counter()
                try:
                    self._pose(row)
                except Exception:  # a viewer glitch must never take the server down
                    if self._stop.is_set():
                        return
                    raise
                self._rendered_seq = seq
                self.frames_rendered += 1
                self.render_times_s.append(time.perf_counter() - t0)
            next_t += period
            delay = next_t - time.perf_counter()
            if delay < -period:  # fell behind: resynchronise rather than burst
                next_t = time.perf_counter()
                delay = 0.0
            self._stop.wait(max(0.0, delay))

    def pose_of(self, row: FloatArray, *, reference: bool = False) -> dict[str, LegPose]:
        """The leg poses a telemetry row gives (measured, or the reference with ``reference``)."""
        cols = self._q_cols["q_ref" if reference else "q"]
        return {
            side: self.leg_chains[side].pose(np.array([_pick(row, i) for i in cols[side]]))
            for side in SIDES
        }

    def _pose(self, row: FloatArray) -> None:
        if row.shape[0] < self._ncols():
            raise ValueError(f"telemetry row has {row.shape[0]} columns, need {self._ncols()}")
        poses = self.pose_of(row)
        ghosts = self.pose_of(row, reference=True)
        with self.server.atomic():
            for side in SIDES:
                pose = poses[side]
                self.legs[side].set_pose(pose)
                self.ghosts[side].set_pose(ghosts[side])
                taxels = np.array([_pick(row, i) for i in self.ch.taxels[side]])
                key = taxels.tobytes()
                if self._last_taxels.get(side) != key:
                    self._last_taxels[side] = key
                    self.heat[side].colors = pressure_colors(self.heat_w[side] @ taxels, 250.0)
                grf = _pick(row, self.ch.grf[side])
                cx, cy = (_pick(row, i) for i in self.ch.cop[side])
                cop_w = pose.sole_m + pose.foot_R @ np.array([cx, cy, 0.0])
                tip = cop_w + np.array([0.0, 0.0, max(grf, 0.0) * GRF_ARROW_M_PER_N])
                self.grf_arrows[side].points = np.array([[cop_w, tip]], dtype=np.float32)
                if grf > MIN_CONTACT_N:
                    self._trace[side].append(cop_w)
                    self.cop_trace[side].points = np.array(self._trace[side], dtype=np.float32)
                for joint in self.legs[side].actuators:
                    tau = abs(_pick(row, self.ch.tau[side].get(joint, -1)))
                    rated = self._rated.get(f"{side}_{joint}", 60.0)
                    rgb = pressure_colors(np.array([tau]), rated)[0]
                    self.legs[side].set_actuator_color(
                        joint, (int(rgb[0]), int(rgb[1]), int(rgb[2]))
                    )
            harness = _pick(row, self.ch.harness)
            top = self._harness_base
            self.harness_arrow.points = np.array(
                [[top, top + np.array([0.0, 0.0, max(harness, 0.0) * HARNESS_ARROW_M_PER_N])]],
                dtype=np.float32,
            )
            text = f"harness {harness:.0f} N"
            if self.harness_label.text != text:
                self.harness_label.text = text

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        with contextlib.suppress(Exception):
            self.server.stop()


class _Subscription(Protocol):
    channels: tuple[str, ...]

    @property
    def closed(self) -> bool: ...

    def get(self, timeout_s: float) -> Any: ...

    def close(self) -> None: ...


class ViewerManager:
    """The live sessions' viewers of one server process: created on demand by the viewer route,
    fed from the runner's ``subscribe()``, closed ``linger_s`` after their session ends."""

    def __init__(self, *, linger_s: float = 120.0, max_viewers: int = 8) -> None:
        self.linger_s = linger_s
        self.max_viewers = max_viewers
        self._viewers: dict[int, SessionViewer] = {}
        self._ended_at: dict[int, float] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._threads: list[threading.Thread] = []  # feed threads and linger timers (shutdown)

    def get(self, session_id: int) -> SessionViewer | None:
        with self._lock:
            return self._viewers.get(session_id)

    def ensure(
        self,
        session_id: int,
        subscribe: Callable[[], _Subscription],
        *,
        device: str | None,
        height_m: float,
        mass_kg: float,
        affected_side: str = "right",
        label: str = "ExoClinic",
    ) -> SessionViewer:
        """The session's viewer, started (and subscribed) if it is not running yet. Raises
        KeyError when the runner does not know the session (it is not live)."""
        with self._lock:
            if self._closed:
                raise RuntimeError("viewer manager is shut down")
            self._reap_locked()
            viewer = self._viewers.get(session_id)
            if viewer is not None:
                return viewer
            if len(self._viewers) >= self.max_viewers:
                raise RuntimeError(f"too many live 3D views (max {self.max_viewers})")
            sub = subscribe()
            try:
                viewer = SessionViewer(
                    channels=sub.channels,
                    device=device,
                    height_m=height_m,
                    mass_kg=mass_kg,
                    affected_side=affected_side,
                    label=label,
                )
            except Exception:
                sub.close()
                raise
            self._viewers[session_id] = viewer
            feed = threading.Thread(
                target=self._feed,
                args=(session_id, viewer, sub),
                name=f"viewer-feed-{session_id}",
                daemon=True,
            )
            self._threads = [t for t in self._threads if t.is_alive()]
            self._threads += [feed, viewer._thread]
        feed.start()
        return viewer

    def _feed(self, session_id: int, viewer: SessionViewer, sub: _Subscription) -> None:
        try:
            while not viewer._stop.is_set():
                batch = sub.get(0.2)
                if batch is not None and len(batch.values):
                    viewer.update(np.asarray(batch.values[-1], dtype=np.float64))
                elif sub.closed:
                    break
        finally:
            sub.close()
            with self._lock:
                self._ended_at[session_id] = time.monotonic()
            # Keep the last pose on screen a while, then free the port and threads.
            with self._lock:
                if not self._closed:
                    timer = threading.Timer(self.linger_s, self._reap)
                    timer.name = f"viewer-linger-{session_id}"
                    timer.daemon = True
                    self._threads.append(timer)
                    timer.start()

    def _reap(self) -> None:
        with self._lock:
            self._reap_locked()

    def _reap_locked(self) -> None:
        now = time.monotonic()
        for sid, t_end in list(self._ended_at.items()):
            if now - t_end >= self.linger_s:
                viewer = self._viewers.pop(sid, None)
                self._ended_at.pop(sid, None)
                if viewer is not None:
                    viewer.close()

    def close(self, timeout_s: float = 5.0) -> None:
        """Server shutdown: stop every viewer (render thread, viser server), cancel the linger
        timers and wait for the feed threads (they unsubscribe). Idempotent."""
        with self._lock:
            self._closed = True
            viewers = list(self._viewers.values())
            self._viewers.clear()
            self._ended_at.clear()
            threads = list(self._threads)
        for t in threads:
            if isinstance(t, threading.Timer):
                t.cancel()
        for v in viewers:
            v.close()
        deadline = time.monotonic() + timeout_s
        for t in threads:
            if t is not threading.current_thread():
                t.join(max(0.0, deadline - time.monotonic()))

    def threads_alive(self) -> list[str]:
        """Names of the feed threads, render threads and timers still running (shutdown tests)."""
        with self._lock:
            threads = list(self._threads)
        return [t.name for t in threads if t.is_alive()]
