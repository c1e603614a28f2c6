"""The session's reference: the plan's trajectory in the patient's range, shaped to the
drives' speeds, from a start pose (what the engine plays and `therapy.feasibility` checks)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from therapy.plan import SessionPlan
from therapy.safety import SafetyConfig
from therapy.trajectories import Blended, build_trajectory
from therapy.treadmill_gait import belt_timing, treadmill_trajectory, uses_treadmill_gait

FloatArray = NDArray[np.float64]


def session_trajectory(
    spec: SessionPlan,
    profile: Any,
    act: Sequence[str],
    cfg: SafetyConfig,
    q0: FloatArray,
    qd0: FloatArray,
) -> Blended:
    """The session's reference from the pose ``q0``/``qd0`` (what `build_kernel` plans and
    `therapy.feasibility` checks): the plan's trajectory in the patient's range, shaped to the
    drives' speeds, ending by ``spec.duration_s``."""
    patient = dict(spec.patient)
    prm = spec.parameters
    rom = cfg.rom_mapping()
    vmax = dict(zip(act, cfg.max_speed_rad_s.tolist(), strict=True))
    blend = float(prm.get("blend_s", 2.0))
    offsets = {k: math.radians(float(v)) for k, v in (prm.get("gait_offsets_deg") or {}).items()}
    traj_kw: dict[str, Any] = {
        "duration_s": spec.duration_s,
        "speed": spec.speed,
        "period_s": prm.get("period_s"),
        "rom_rad": rom,
        "amplitude_scale": float(prm.get("amplitude_scale", 1.0)),
        "blend_s": min(blend, max(spec.duration_s / 4.0, 0.1)),
        "max_speed_rad_s": vmax,
        "offsets_rad": offsets,
    }
    if uses_treadmill_gait(spec.trajectory, spec.scenario, prm.get("trajectory_options")):
        # walking on the belt: stance solved so the foot moves at the belt's speed
        # the pose blends and the clock's ramps are the belt's rest, ramp-up and stop (sim
        # options belt_start_s / gait_blend_in_s / belt_stop_at_s; device_factory sets
        # them from the same numbers)
        pose_s, ramp_s, stop_s = belt_timing(spec.sim, spec.duration_s, spec.period_s)
        traj: Blended = treadmill_trajectory(
            profile,
            patient,
            act,
            q0,
            qd0,
            belt_speed_m_s=(spec.sim or {}).get("treadmill_speed_m_s"),
            pose_s=pose_s,
            ramp_s=ramp_s,
            stop_s=stop_s,
            **traj_kw,
        )
    else:
        traj = build_trajectory(
            spec.trajectory, act, q0, qd0, options=prm.get("trajectory_options"), **traj_kw
        )
    if traj.duration_s > spec.duration_s:
        traj.end_by(spec.duration_s)
    return traj
