"""Readable MJCF of patient + exoskeleton, generated from a device profile and anthropometrics.

Menagerie layout: ``<device>.xml`` (pelvis, both legs, exo links, actuators, sensors) and a
``scene.xml`` that includes it and adds the scenario's world (floor, treadmill belt, chair,
bed, lights). Default classes keep visual geoms (no contact, no mass) apart from collision
geoms (the plantar taxels, limb capsules for chair and bed).

Masses: every leg body takes its inertial from the profile's ``DHChain`` link (patient segment
plus exo link, as the profile defines it), so MuJoCo and ``therapy`` RNEA see the same leg. The
pelvis carries the rest of the patient (``anthropometrics.body_mass_split_kg``), the exo's
pelvis frame and the optional back load.

Friction (``friction=True``): the profile's Stribeck model is split into MuJoCo's
``frictionloss`` (the Coulomb level T_C, solved as a constraint, so it holds a joint at rest
without chatter) and ``damping`` (the viscous f, integrated implicitly). The Stribeck hump
above T_C lives only below ~3·ω_brk (0.03 rad/s in the thesis) and is left out: at the
velocities of therapy (> 0.1 rad/s) the two agree to the hump's tail, exp(−(ω/ω_St)²) ≈ 0.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim._legs import (
    SIDES,
    JointModel,
    PatientModel,
    joint_frames_at_zero,
    joint_models,
    link_inertial,
    tool_pose_at_zero,
)
from sim._options import (
    HARNESS_TRAVEL_M,
    PAPER_003_KNEE_SPRING_NM_PER_RAD,
    SCENARIOS,
    SimOptions,
)
from sim._patient import patient_gains
from therapy import anthropometrics
from therapy.device import TAXEL_LAYOUT_FRAC, TAXEL_NAMES

Float = NDArray[np.float64]
GRAVITY_M_S2 = 9.81

#: Taxel centres in the foot frame as fractions of foot length (x toward the toes) and of foot
#: width (y, + = medial); the ankle sits 23 % of the foot length in front of the heel.
_TAXEL_LAYOUT = TAXEL_LAYOUT_FRAC
TAXEL_RADIUS_M = 0.012
HARNESS_WALK_DROP_M = 0.03  # the support spring's preload point, below standing height
HARNESS_TRAVEL_CENTRE_M = -0.02  # the ±50 mm travel is centred here (relative to standing)
#: Robot-assisted gait training runs slower than free overground walking (0.5–0.9 m/s); the
#: walker's normal-cadence stride (Schwartz "Free", 1.14 s) matches the belt at ≈ 0.6 m/s.
TREADMILL_DEFAULT_SPEED_M_S = 0.6
#: Shoe sole and heel pad: a slightly over-damped contact (MuJoCo solref: time constant, ratio).
TAXEL_SOLREF = "0.04 1"
TAXEL_SOLIMP = "0.3 0.95 0.01"
#: The belt keeps MuJoCo's default contact parameters; a taxel–belt contact mixes the two
#: (solmix 1 each: the mean of solref and solimp, the larger friction), as MuJoCo does for a
#: geom pair found by its collision detection.
_MJ_DEFAULT_SOLREF = (0.02, 1.0)
_MJ_DEFAULT_SOLIMP = (0.9, 0.95, 0.001, 0.5, 2.0)
BELT_FRICTION = (1.0, 0.005, 0.0001)
#: Scenarios whose world has furniture for the limb capsules (conaffinity 2).
_FURNITURE_SCENARIOS = ("seated", "sit-to-stand", "supine")
#: The belt's velocity servo (last actuator; off unless SimulatedExo.advance_many runs).
BELT_DRIVE = "belt_drive"
#: Scenarios where the feet stand on the treadmill belt.
BELT_SCENARIOS = ("treadmill", "hemiplegic")


def belt_pair_params() -> dict[str, str]:
    """The ``<pair>`` attributes of a taxel–belt contact: exactly what MuJoCo's mixing of the
    taxel's and the belt's geom parameters gives a dynamically found contact."""
    t_ref = [float(x) for x in TAXEL_SOLREF.split()]
    t_imp = [float(x) for x in TAXEL_SOLIMP.split()] + list(_MJ_DEFAULT_SOLIMP[3:])
    mix = 0.5
    ref = [mix * a + (1.0 - mix) * b for a, b in zip(t_ref, _MJ_DEFAULT_SOLREF, strict=True)]
    imp = [mix * a + (1.0 - mix) * b for a, b in zip(t_imp, _MJ_DEFAULT_SOLIMP, strict=True)]
    slide, spin, roll = BELT_FRICTION  # taxel and belt friction are equal: max = either
    return {
        "condim": "3",
        "friction": " ".join(repr(x) for x in (slide, slide, spin, roll, roll)),
        "solref": " ".join(repr(x) for x in ref),
        "solimp": " ".join(repr(x) for x in imp),
    }


#: The knee-displacement coupling is a rigid mechanism (paper 002's cam): a hard equality
#: (2 ms time constant, impedance 0.9999 at any violation) so it does not sag under load.
KNEE_COUPLING_SOLREF = "0.002 1"
KNEE_COUPLING_SOLIMP = "0.9999 0.9999 0.001 0.5 2"
FOOT_HEEL_FRAC = 0.23
FOOT_WIDTH_FRAC = 0.38  # of foot length


@dataclass
class LegLayout:
    """Where things sit in one leg (chain frame = hip-joint frame, x fwd, z up, q = 0)."""

    side: str
    joints: tuple[JointModel, ...]
    local: Float  # (n, 4, 4)
    world: Float  # (n, 4, 4)
    knee_m: Float
    ankle_m: Float
    foot_m: Float  # (4, 4) foot frame (sole, x toes, y left, z up) at q = 0
    foot_body: int  # index of the joint body that carries the foot
    taxel_foot_m: Float  # (K, 2) taxel xy in the foot frame (x toes, y left)


@dataclass
class ModelSpec:
    """The generated MJCF plus the facts the runtime needs (names, geometry, masses)."""

    name: str
    scenario: str
    model_xml: str
    scene_xml: str
    leg_joint_names: tuple[str, ...]
    joint_names: tuple[str, ...]  # device level, left leg first
    actuated_joint_names: tuple[str, ...]
    joints: dict[str, JointModel]  # by device-level name
    legs: dict[str, LegLayout]
    total_mass_kg: float  # patient + device + back load (what the feet or harness carry)
    patient_mass_kg: float
    device_mass_kg: float
    harness_preload_n: float
    harness_stiffness_n_per_m: float
    pelvis_joint: str  # "fixed" | "free" | "slides"
    init_q: dict[str, float]  # initial joint angles by device-level name
    init_pelvis_m: tuple[float, float, float]
    stand_hip_height_m: float
    foot_length_m: float
    foot_width_m: float
    belt_speed_m_s: float
    affected_side: str
    extras: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# small XML helpers
# ---------------------------------------------------------------------------------------------


def _f(x: float) -> str:
    s = f"{x:.12g}"
    return "0" if s == "-0" else s


def _v(xs: Iterable[float]) -> str:
    return " ".join(_f(float(x)) for x in xs)


def _quat(r: Float) -> Float:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    t = np.trace(r)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    qa = np.array(q)
    return qa / np.linalg.norm(qa)


def _pose_attrs(t: Float) -> dict[str, str]:
    out = {}
    if np.linalg.norm(t[:3, 3]) > 1e-12:
        out["pos"] = _v(t[:3, 3])
    if not np.allclose(t[:3, :3], np.eye(3), atol=1e-12):
        out["quat"] = _v(_quat(t[:3, :3]))
    return out


def _sub(parent: ET.Element, tag: str, **attrs: Any) -> ET.Element:
    return ET.SubElement(parent, tag, {k: str(v) for k, v in attrs.items() if v is not None})


def _to_local(t_world_body: Float, p_world: Float) -> Float:
    inv = np.linalg.inv(t_world_body)
    return (inv @ np.append(p_world, 1.0))[:3]


def _xml_text(root: ET.Element) -> str:
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"


# ---------------------------------------------------------------------------------------------
# leg layout
# ---------------------------------------------------------------------------------------------


def _leg_layout(
    side: str, chain: Any, joints: tuple[JointModel, ...], ankle_h: float, foot_len: float
) -> LegLayout:
    names = [j.name for j in joints]
    if chain.n != len(joints):
        raise ValueError(f"profile chain has {chain.n} links but {len(joints)} joints")
    local, world, _ = joint_frames_at_zero(chain)
    foot = tool_pose_at_zero(chain)  # the profile's tool frame is the foot frame on the sole
    ankle = foot[:3, 3] + foot[:3, 2] * ankle_h
    if "knee_flexion" in names:
        knee = world[names.index("knee_flexion"), :3, 3].copy()
    else:
        knee = 0.5 * ankle
    if ankle[2] > -0.3:
        raise ValueError(
            f"profile chain's ankle sits {ankle[2]:.3f} m from the hip at q=0: the standing pose "
            "must hang the leg down the chain frame's -z"
        )
    medial = -1.0 if side == "left" else 1.0  # +y is left: the left foot's medial side is -y
    width = FOOT_WIDTH_FRAC * foot_len
    taxels = np.array(
        [
            (_TAXEL_LAYOUT[k][0] * foot_len, medial * _TAXEL_LAYOUT[k][1] * width)
            for k in TAXEL_NAMES
        ]
    )
    return LegLayout(
        side=side,
        joints=joints,
        local=local,
        world=world,
        knee_m=knee,
        ankle_m=ankle,
        foot_m=foot,
        foot_body=len(joints) - 1,
        taxel_foot_m=taxels,
    )


# ---------------------------------------------------------------------------------------------
# the generator
# ---------------------------------------------------------------------------------------------


def _mass_of(profile: Any, key: str) -> float:
    masses = getattr(profile, "exo_link_mass_kg", None) or {}
    return float(masses.get(key, 0.0)) if isinstance(masses, Mapping) else 0.0


def build_model_spec(
    profile: Any, patient: PatientModel, scenario: str, opts: SimOptions
) -> ModelSpec:
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario must be one of {', '.join(SCENARIOS)}, got {scenario!r}")
    h, m = patient.height_m, patient.mass_kg
    method = str(patient.raw.get("anthropometrics") or profile.anthropometrics_method)
    lengths = profile.segment_lengths_m(patient.raw)
    ankle_h, foot_len = float(lengths["ankle_height"]), float(lengths["foot"])
    joints = joint_models(profile, patient)
    leg_names = tuple(j.name for j in joints)
    chains = {s: profile.chain(patient.raw, side=s) for s in SIDES}
    legs = {s: _leg_layout(s, chains[s], joints, ankle_h, foot_len) for s in SIDES}

    affected = patient.affected_side
    if affected == "none" and (
        scenario == "hemiplegic" or getattr(profile, "actuated_legs", "both") == "affected"
    ):
        affected = "left"  # paper 003: the active section is on the left (paralysed) leg
    actuated_legs: tuple[str, ...] = tuple(profile.actuated_sides(affected))
    if scenario == "hemiplegic":
        actuated_legs = (affected,)

    # masses ---------------------------------------------------------------------------------
    leg_chain_mass = float(sum(link.mass for link in chains["left"].links))
    split = anthropometrics.body_mass_split_kg(h, m, method)
    upper_kg = float(split["upper_body_kg"])
    patient_leg_kg = float(split["leg_kg"])
    exo_leg_kg = max(0.0, leg_chain_mass - patient_leg_kg)
    exo_pelvis_kg = _mass_of(profile, "pelvis")
    pelvis_kg = upper_kg + exo_pelvis_kg
    device_kg = exo_pelvis_kg + 2.0 * exo_leg_kg
    total_kg = pelvis_kg + 2.0 * leg_chain_mass + opts.back_load_kg
    weight_n = total_kg * GRAVITY_M_S2

    base_y = abs(float(chains["left"].base[1, 3]))
    hip_half_w = 0.0 if base_y > 0.02 else 0.05 * h  # the profile's base may hold the hip offset
    stand_hip_z = -float(legs["left"].foot_m[2, 3])  # hip height with the soles on the ground
    l_thigh = float(np.linalg.norm(legs["left"].knee_m))
    l_shank = float(np.linalg.norm(legs["left"].ankle_m - legs["left"].knee_m))
    r_thigh, r_shank = 0.075 * l_thigh / 0.42 * 0.85, 0.05

    # scenario ---------------------------------------------------------------------------------
    init_q = {f"{s}_{j}": 0.0 for s in SIDES for j in leg_names}
    pelvis_rot = np.eye(3)
    pelvis_pos = np.array([0.0, 0.0, stand_hip_z])
    pelvis_joint = "fixed"
    bws_default = {"treadmill": 30.0, "hemiplegic": 30.0}.get(scenario, 0.0)
    bws = opts.body_weight_support_pct if opts.body_weight_support_pct is not None else bws_default
    if bws and scenario not in ("treadmill", "hemiplegic", "overground"):
        raise ValueError(
            f"body_weight_support_pct applies to treadmill, hemiplegic and overground, not {scenario}"
        )
    belt_speed = 0.0
    if scenario in ("treadmill", "hemiplegic"):
        belt_speed = (
            opts.treadmill_speed_m_s
            if opts.treadmill_speed_m_s is not None
            else (TREADMILL_DEFAULT_SPEED_M_S if scenario == "treadmill" else 0.4)
        )
    elif opts.treadmill_speed_m_s:
        raise ValueError(f"treadmill_speed_m_s applies to treadmill and hemiplegic, not {scenario}")
    if scenario == "suspended":
        pelvis_pos[2] = stand_hip_z + 0.3
    elif scenario in ("treadmill", "hemiplegic"):
        pelvis_joint = "slides"
    elif scenario == "overground":
        pelvis_joint = "free"
    elif scenario in ("seated", "sit-to-stand"):
        pelvis_pos[2] = l_shank + ankle_h + 0.002
        pelvis_joint = "fixed" if scenario == "seated" else "slides"
        for s in SIDES:
            for jn, ang in (("hip_flexion", math.pi / 2), ("knee_flexion", math.pi / 2)):
                if jn in leg_names:
                    lo, hi = joints[leg_names.index(jn)].range
                    init_q[f"{s}_{jn}"] = min(max(ang, lo), hi)
    elif scenario == "supine":
        # lying on the back: body z (head) → world −x, body x (front) → world +z
        pelvis_rot = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
        pelvis_pos = np.array([0.0, 0.0, 0.5 + r_thigh + 0.002])

    # harness: vertical spring-damper whose preload carries bws % of the weight at the centre
    k_h = opts.harness_stiffness_n_per_m or (0.1 * weight_n / HARNESS_TRAVEL_M)
    preload = bws / 100.0 * weight_n
    # the frame lets the pelvis travel ±50 mm about the walking hip height (2.5 cm below standing)
    harness_centre = stand_hip_z - HARNESS_WALK_DROP_M

    # springs: the profile's, or paper 003's knee spring in sit-to-stand
    knee_k = opts.knee_spring_k_nm_per_rad
    if knee_k is None and scenario == "sit-to-stand":
        knee_k = max(
            joints[leg_names.index("knee_flexion")].spring_k_nm_per_rad
            if "knee_flexion" in leg_names
            else 0.0,
            PAPER_003_KNEE_SPRING_NM_PER_RAD,
        )

    name = str(profile.name)
    root = ET.Element("mujoco", model=f"{name} ({scenario})")
    _sub(root, "compiler", angle="radian", autolimits="true")
    opt = _sub(
        root,
        "option",
        timestep="0.001",
        integrator="implicitfast",
        cone="pyramidal",
        solver="Newton",
        iterations="30",
        ls_iterations="10",
    )
    # one kinematic tree and a handful of contacts: island discovery costs ≈ 10 % of an
    # mj_step and solves the same system (identical trajectories)
    _sub(opt, "flag", island="disable", **({} if opts.contacts else {"contact": "disable"}))

    # defaults ------------------------------------------------------------------------------
    default = _sub(root, "default")
    d_exo = _sub(default, "default", **{"class": name})
    _sub(d_exo, "joint", limited="true")
    d_vis = _sub(d_exo, "default", **{"class": "visual"})
    _sub(d_vis, "geom", contype="0", conaffinity="0", group="2", density="0")
    d_col = _sub(d_exo, "default", **{"class": "collision"})
    # limb capsules touch only furniture (chair, bed); elsewhere they stay out of the
    # collision detection altogether
    _sub(
        d_col,
        "geom",
        group="3",
        density="0",
        contype="2" if scenario in _FURNITURE_SCENARIOS else "0",
        conaffinity="0",
        rgba="0.8 0.3 0.3 0.3",
    )
    d_tax = _sub(d_exo, "default", **{"class": "taxel"})
    _sub(
        d_tax,
        "geom",
        type="sphere",
        size=_f(TAXEL_RADIUS_M),
        # the taxels touch the belt or the floor through explicit pairs (scene.xml): no broad
        # phase for them
        contype="0",
        conaffinity="0",
        condim="3",
        friction=" ".join(repr(x) for x in BELT_FRICTION),
        solref=TAXEL_SOLREF,
        solimp=TAXEL_SOLIMP,
        group="3",
        density="0",
        rgba="0.2 0.6 1 0.8",
    )
    _sub(d_tax, "site", type="sphere", size=_f(TAXEL_RADIUS_M + 0.006), group="4")
    d_mot = _sub(d_exo, "default", **{"class": "motor"})
    _sub(d_mot, "motor", ctrllimited="true")
    d_pat = _sub(d_exo, "default", **{"class": "patient"})
    _sub(d_pat, "general", ctrllimited="false", forcelimited="true", group="3")

    asset = _sub(root, "asset")
    _sub(asset, "material", name="skin", rgba="0.87 0.72 0.62 1")
    _sub(asset, "material", name="exo_metal", rgba="0.55 0.58 0.62 1")
    _sub(asset, "material", name="cuff", rgba="0.1 0.3 0.6 1")
    _sub(asset, "material", name="load", rgba="0.4 0.3 0.2 1")

    world = _sub(root, "worldbody")
    pelvis_t = np.eye(4)
    pelvis_t[:3, :3] = pelvis_rot
    pelvis_t[:3, 3] = pelvis_pos
    pelvis = _sub(world, "body", name="pelvis", childclass=name, **_pose_attrs(pelvis_t))
    hat_com_z = 0.18 * h  # trunk-arms-head centre of mass above the hips
    ixx = pelvis_kg * (0.12 * h) ** 2
    izz = pelvis_kg * (0.06 * h) ** 2
    _sub(
        pelvis,
        "inertial",
        pos=_v((0.0, 0.0, hat_com_z * upper_kg / pelvis_kg)),
        mass=_f(pelvis_kg),
        diaginertia=_v((ixx, ixx, izz)),
    )
    if pelvis_joint == "free":
        _sub(pelvis, "freejoint", name="pelvis_free")
    elif pelvis_joint == "slides":
        travel = HARNESS_TRAVEL_M
        k_xy = 0.5 * weight_n / travel  # the frame holds the pelvis fore-aft and sideways
        c_xy = 2.0 * 0.7 * math.sqrt(k_xy * total_kg)
        if scenario == "sit-to-stand":
            _sub(
                pelvis,
                "joint",
                name="pelvis_tx",
                type="slide",
                axis="1 0 0",
                range=_v((-0.1, l_thigh + 0.15)),
                damping=_f(50.0),
            )
            _sub(
                pelvis,
                "joint",
                name="pelvis_tz",
                type="slide",
                axis="0 0 1",
                range=_v((-0.05, stand_hip_z - pelvis_pos[2] + 0.05)),
                damping=_f(50.0),
            )
        else:
            for ax, nm in (("1 0 0", "pelvis_tx"), ("0 1 0", "pelvis_ty")):
                _sub(
                    pelvis,
                    "joint",
                    name=nm,
                    type="slide",
                    axis=ax,
                    range=_v((-travel, travel)),
                    stiffness=_f(k_xy),
                    damping=_f(c_xy),
                )
            c_z = 2.0 * 0.3 * math.sqrt(k_h * total_kg)
            ref = harness_centre - stand_hip_z + (preload / k_h if preload else 0.0)
            _sub(
                pelvis,
                "joint",
                name="pelvis_tz",
                type="slide",
                axis="0 0 1",
                range=_v(
                    (
                        HARNESS_TRAVEL_CENTRE_M - travel,
                        HARNESS_TRAVEL_CENTRE_M + travel,
                    )
                ),
                stiffness=_f(k_h if preload else 0.0),
                springref=_f(ref),
                damping=_f(c_z),
            )
    # pelvis visuals: trunk, head, pelvis frame of the exo
    _sub(
        pelvis,
        "geom",
        name="pelvis_visual",
        **{"class": "visual"},
        type="box",
        size=_v((0.09, hip_half_w + 0.03, 0.07)),
        pos=_v((0, 0, 0.05)),
        material="skin",
    )
    _sub(
        pelvis,
        "geom",
        name="trunk_visual",
        **{"class": "visual"},
        type="capsule",
        fromto=_v((0, 0, 0.12, 0, 0, 0.36 * h)),
        size=_f(0.07 * h),
        material="skin",
    )
    _sub(
        pelvis,
        "geom",
        name="head_visual",
        **{"class": "visual"},
        type="sphere",
        pos=_v((0, 0, 0.47 * h)),
        size=_f(0.065 * h),
        material="skin",
    )
    _sub(
        pelvis,
        "geom",
        name="exo_pelvis_frame",
        **{"class": "visual"},
        type="box",
        pos=_v((-0.11, 0, 0.06)),
        size=_v((0.015, hip_half_w + 0.06, 0.05)),
        material="exo_metal",
    )
    if opts.back_load_kg > 0:
        load = _sub(pelvis, "body", name="back_load", pos=_v((-0.12, 0.0, 0.30)))
        _sub(
            load,
            "inertial",
            pos="0 0 0",
            mass=_f(opts.back_load_kg),
            diaginertia=_v([opts.back_load_kg * 0.02] * 3),
        )
        _sub(
            load,
            "geom",
            name="back_load_visual",
            **{"class": "visual"},
            type="box",
            size=_v((0.08, 0.16, 0.2)),
            material="load",
        )

    # legs ------------------------------------------------------------------------------------
    device_joint_names: list[str] = []
    actuated: list[str] = []
    joint_by_name: dict[str, JointModel] = {}
    for s in SIDES:
        lay = legs[s]
        chain = chains[s]
        y = hip_half_w if s == "left" else -hip_half_w
        parent = _sub(pelvis, "body", name=f"{s}_hip_mount", pos=_v((0.0, y, 0.0)))
        seg_joint = {seg: i for i, jm in enumerate(joints) for seg in jm.segments}
        _, _, bs = joint_frames_at_zero(chain)
        pending: list[int] = []  # massless links wait for the next link with mass
        for i, (link, jm) in enumerate(zip(chain.links, joints, strict=True)):
            full = f"{s}_{jm.name}"
            device_joint_names.append(full)
            joint_by_name[full] = jm
            mass, com, inertia = link_inertial(link, bs[i])
            if mass <= 0.0 and i < len(joints) - 1:
                pending.append(i)
                continue
            if mass <= 0.0:
                raise ValueError(f"{profile.name}: the last link ({jm.name}) carries no mass")
            group = [*pending, i]
            pending = []
            # one body per link with mass, at joint frame i; the massless links' joints sit in
            # it too, placed where their joint frames are (MuJoCo applies a body's joints in
            # order, each in the frame moved by the ones before — exactly the chain's product)
            t_rel = np.eye(4)
            for k in group:
                t_rel = t_rel @ lay.local[k]
            body = _sub(parent, "body", name=f"{s}_{jm.name}_link", **_pose_attrs(t_rel))
            _sub(
                body,
                "inertial",
                pos=_v(com),
                mass=_f(mass),
                fullinertia=_v(
                    (
                        inertia[0, 0],
                        inertia[1, 1],
                        inertia[2, 2],
                        inertia[0, 1],
                        inertia[0, 2],
                        inertia[1, 2],
                    )
                ),
            )
            for k in group:
                jk = joints[k]
                # joint k's frame in this body's frame at q = 0
                after = np.eye(4)
                for kk in group[group.index(k) + 1 :]:
                    after = after @ lay.local[kk]
                in_body = np.asarray(np.linalg.inv(after), dtype=np.float64)
                _sub(
                    body,
                    "joint",
                    **_joint_attrs(
                        f"{s}_{jk.name}", jk, in_body, s in actuated_legs, opts, knee_k, scenario
                    ),
                )
                if jk.actuated and s in actuated_legs:
                    actuated.append(f"{s}_{jk.name}")
            t_body = lay.world[i]
            if seg_joint.get("thigh") in group:
                _limb(body, t_body, f"{s}_thigh", np.zeros(3), lay.knee_m, r_thigh, y)
            if seg_joint.get("shank") in group:
                _limb(body, t_body, f"{s}_shank", lay.knee_m, lay.ankle_m, r_shank, y)
            if i == lay.foot_body:
                _foot(body, t_body, s, lay, foot_len, ankle_h)
            parent = body

    # actuators and sensors ----------------------------------------------------------------
    act_el = _sub(root, "actuator")
    for full in actuated:
        jm = joint_by_name[full]
        lim = jm.peak_torque_nm / jm.gear_ratio
        _sub(
            act_el,
            "motor",
            name=full,
            joint=full,
            gear=_f(jm.gear_ratio),
            ctrlrange=_v((-lim, lim)),
            **{"class": "motor"},
        )
    # the patient's own muscles: one position servo per joint (gains set at run time from the
    # patient's strength; here the nominal, full-strength values)
    max_t, kp_p, kd_p = patient_gains(device_joint_names, m)
    for i, full in enumerate(device_joint_names):
        if max_t[i] <= 0.0:
            continue
        _sub(
            act_el,
            "general",
            name=f"patient_{full}",
            joint=full,
            gainprm=_f(kp_p[i]),
            biastype="affine",
            biasprm=_v((0.0, -kp_p[i], -kd_p[i])),
            forcerange=_v((-max_t[i], max_t[i])),
            **{"class": "patient"},
        )
    couplings = [(s, jm) for s in SIDES for jm in joints if jm.coupling == "knee_eq1"]
    if couplings and "knee_flexion" in leg_names:
        eq = _sub(root, "equality")
        lo, hi = joints[leg_names.index("knee_flexion")].range
        x = np.linspace(lo, hi, 200)
        # paper 002 eq. (1) is a quintic in degrees; MuJoCo's joint coupling takes a quartic
        # in rad: the file carries a least-squares fit over the patient's knee range (residual
        # in extras); SimulatedExo replaces it each tick by the quintic's local expansion
        coef = np.polynomial.polynomial.polyfit(x, profile.knee_displacement_m(x), 4)
        resid = float(
            np.max(
                np.abs(np.polynomial.polynomial.polyval(x, coef) - profile.knee_displacement_m(x))
            )
        )
        for s, jm in couplings:
            _sub(
                eq,
                "joint",
                name=f"{s}_{jm.name}_coupling",
                joint1=f"{s}_{jm.name}",
                joint2=f"{s}_knee_flexion",
                polycoef=_v(coef),
                solref=KNEE_COUPLING_SOLREF,
                solimp=KNEE_COUPLING_SOLIMP,
            )
    else:
        resid = 0.0
    sens = _sub(root, "sensor")
    for side in SIDES:
        for taxel in TAXEL_NAMES:
            _sub(sens, "touch", name=f"{side}_{taxel}", site=f"{side}_{taxel}_site")

    if not opts.visuals:
        # headless: drop the look-only geoms (≈ 20 % of an mj_step goes to placing them)
        for parent in root.iter():
            for child in list(parent):
                if child.tag == "geom" and child.get("class") == "visual":
                    parent.remove(child)
    model_xml = _xml_text(root)
    scene_xml = _scene_xml(name, scenario, l_thigh, pelvis_pos, r_thigh)
    init_pelvis = (float(pelvis_pos[0]), float(pelvis_pos[1]), float(pelvis_pos[2]))
    return ModelSpec(
        name=name,
        scenario=scenario,
        model_xml=model_xml,
        scene_xml=scene_xml,
        leg_joint_names=leg_names,
        joint_names=tuple(device_joint_names),
        actuated_joint_names=tuple(actuated),
        joints=joint_by_name,
        legs=legs,
        total_mass_kg=total_kg,
        patient_mass_kg=m,
        device_mass_kg=device_kg,
        harness_preload_n=preload,
        harness_stiffness_n_per_m=k_h if preload else 0.0,
        pelvis_joint=pelvis_joint,
        init_q=init_q,
        init_pelvis_m=init_pelvis,
        stand_hip_height_m=stand_hip_z,
        foot_length_m=foot_len,
        foot_width_m=FOOT_WIDTH_FRAC * foot_len,
        belt_speed_m_s=belt_speed,
        affected_side=affected,
        extras={
            "knee_coupling_fit_residual_m": resid,
            "bws_pct": bws,
            "knee_spring_k_nm_per_rad": knee_k,
            "l_thigh_m": l_thigh,
            "l_shank_m": l_shank,
            "ankle_height_m": ankle_h,
        },
    )


def _joint_attrs(
    name: str,
    jm: JointModel,
    t_in_body: Float,
    leg_actuated: bool,
    opts: SimOptions,
    knee_k: float | None,
    scenario: str,
) -> dict[str, str]:
    lo, hi = jm.range
    attrs: dict[str, str] = {
        "name": name,
        "type": "slide" if jm.kind == "prismatic" else "hinge",
        "axis": _v(t_in_body[:3, 2]),
        "range": _v((lo, hi)),
    }
    if np.linalg.norm(t_in_body[:3, 3]) > 1e-12:
        attrs["pos"] = _v(t_in_body[:3, 3])
    act_here = jm.actuated and leg_actuated
    if act_here and jm.armature_kgm2 > 0:
        attrs["armature"] = _f(jm.armature_kgm2)  # rotor inertia reflected through the gear
    if opts.friction and act_here:
        if jm.coulomb_nm > 0:
            attrs["frictionloss"] = _f(jm.coulomb_nm)
        if jm.viscous_nm_s_per_rad > 0:
            attrs["damping"] = _f(jm.viscous_nm_s_per_rad)
    k_spring = jm.spring_k_nm_per_rad
    if jm.name == "knee_flexion" and knee_k is not None:
        k_spring = knee_k
    if opts.spring and k_spring > 0 and (act_here or scenario == "sit-to-stand"):
        attrs["stiffness"] = _f(k_spring)
        attrs["springref"] = _f(jm.spring_rest_rad)
    return attrs


def _limb(
    body: ET.Element, t_body: Float, name: str, p0: Float, p1: Float, r: float, y: float
) -> None:
    """Patient segment (visual + collision capsule) and the exo link beside it, with two cuffs."""
    a, b = _to_local(t_body, p0), _to_local(t_body, p1)
    ft = _v(np.concatenate([a + 0.1 * (b - a), b - 0.08 * (b - a)]))
    _sub(
        body,
        "geom",
        name=f"{name}_visual",
        **{"class": "visual"},
        type="capsule",
        fromto=ft,
        size=_f(r),
        material="skin",
    )
    _sub(
        body,
        "geom",
        name=f"{name}_collision",
        **{"class": "collision"},
        type="capsule",
        fromto=ft,
        size=_f(r),
    )
    out = np.array([0.0, (1.0 if y > 0 else -1.0) * (r + 0.025), 0.0])
    ea, eb = _to_local(t_body, p0 + out), _to_local(t_body, p1 + out)
    _sub(
        body,
        "geom",
        name=f"{name}_exo_link",
        **{"class": "visual"},
        type="capsule",
        fromto=_v(np.concatenate([ea, eb])),
        size="0.012",
        material="exo_metal",
    )
    for frac in (0.3, 0.7):
        c = _to_local(t_body, p0 + frac * (p1 - p0))
        _sub(
            body,
            "geom",
            name=f"{name}_cuff_{int(frac * 100)}",
            **{"class": "visual"},
            type="sphere",
            pos=_v(c),
            size=_f(r + 0.01),
            material="cuff",
            rgba="0.1 0.3 0.6 0.35",
        )


def _foot(
    body: ET.Element, t_body: Float, side: str, lay: LegLayout, foot_len: float, ankle_h: float
) -> None:
    """The foot frame (site), the sole's taxels (collision spheres + touch sites), a visual."""
    t_foot = lay.foot_m
    t_rel = np.linalg.inv(t_body) @ t_foot
    _sub(body, "site", name=f"{side}_foot", group="4", **_pose_attrs(t_rel))
    for k, (x, y) in zip(TAXEL_NAMES, lay.taxel_foot_m, strict=True):
        p = _to_local(t_body, (t_foot @ np.array([x, y, TAXEL_RADIUS_M, 1.0]))[:3])
        _sub(body, "geom", name=f"{side}_{k}", **{"class": "taxel"}, pos=_v(p))
        _sub(body, "site", name=f"{side}_{k}_site", **{"class": "taxel"}, pos=_v(p))
    width = FOOT_WIDTH_FRAC * foot_len
    centre = t_foot @ np.array([(0.5 - FOOT_HEEL_FRAC) * foot_len, 0.0, 0.5 * ankle_h, 1.0])
    c = _to_local(t_body, centre[:3])
    r_rel = t_rel[:3, :3]
    _sub(
        body,
        "geom",
        name=f"{side}_foot_visual",
        **{"class": "visual"},
        type="box",
        pos=_v(c),
        quat=_v(_quat(r_rel)),
        size=_v((0.5 * foot_len, 0.5 * width, 0.45 * ankle_h)),
        material="skin",
    )


def _taxel_pairs(root: ET.Element, ground: str) -> None:
    """Taxel–ground (belt or floor) contacts as explicit pairs, with the parameters MuJoCo would
    mix for them (both grounds keep MuJoCo's defaults): the collision detection then skips its
    broad phase for the feet."""
    contact = _sub(root, "contact")
    params = belt_pair_params()
    for side in SIDES:
        for k in TAXEL_NAMES:
            _sub(contact, "pair", geom1=f"{side}_{k}", geom2=ground, **params)


def _scene_xml(name: str, scenario: str, l_thigh: float, pelvis_pos: Float, r_thigh: float) -> str:
    root = ET.Element("mujoco", model=f"{name} scene ({scenario})")
    _sub(root, "include", file="exo.xml")
    _sub(root, "statistic", center="0.3 0 0.8", extent="2.0")
    vis = _sub(root, "visual")
    _sub(vis, "headlight", diffuse="0.6 0.6 0.6", ambient="0.3 0.3 0.3", specular="0 0 0")
    _sub(vis, "global", azimuth="150", elevation="-20")
    asset = _sub(root, "asset")
    _sub(
        asset,
        "texture",
        type="skybox",
        builtin="gradient",
        rgb1="0.3 0.5 0.7",
        rgb2="0 0 0",
        width="512",
        height="3072",
    )
    _sub(
        asset,
        "texture",
        type="2d",
        name="groundplane",
        builtin="checker",
        mark="edge",
        rgb1="0.2 0.3 0.4",
        rgb2="0.1 0.2 0.3",
        markrgb="0.8 0.8 0.8",
        width="300",
        height="300",
    )
    _sub(
        asset,
        "material",
        name="groundplane",
        texture="groundplane",
        texuniform="true",
        texrepeat="5 5",
        reflectance="0.2",
    )
    _sub(asset, "material", name="belt", rgba="0.15 0.15 0.15 1")
    _sub(asset, "material", name="furniture", rgba="0.5 0.35 0.2 1")
    world = _sub(root, "worldbody")
    _sub(world, "light", pos="0 0 3.5", dir="0 0 -1", directional="true")
    on_belt = scenario in ("treadmill", "hemiplegic")
    _sub(
        world,
        "geom",
        name="floor",
        type="plane",
        size="0 0 0.05",
        material="groundplane",
        pos="0 0 -0.1" if on_belt else "0 0 0",
        contype="0",
        conaffinity="0" if on_belt else "1",
    )
    if on_belt:
        belt = _sub(world, "body", name="belt", pos="0 0 -0.02")
        _sub(belt, "joint", name="belt_x", type="slide", axis="1 0 0")
        _sub(belt, "inertial", pos="0 0 0", mass="1000", diaginertia="100 100 100")
        _sub(
            belt,
            "geom",
            name="belt",
            type="box",
            size="60 0.4 0.02",
            material="belt",
            contype="0",
            conaffinity="1",
            friction="1.0 0.005 0.0001",
        )
        _sub(
            world,
            "geom",
            name="treadmill_frame",
            type="box",
            pos="-0.2 0 1.6",
            size="0.04 0.6 0.04",
            contype="0",
            conaffinity="0",
            rgba="0.7 0.7 0.7 1",
        )
        _taxel_pairs(root, "belt")
        # the belt's drive for SimulatedExo.advance_many (C-stepped chunks, where the belt
        # velocity cannot be set per tick): a velocity servo, gain 0 (off) in the model
        _sub(_sub(root, "actuator"), "velocity", name=BELT_DRIVE, joint="belt_x", kv="0")
    else:
        _taxel_pairs(root, "floor")
    if scenario in ("seated", "sit-to-stand"):
        top = float(pelvis_pos[2]) - r_thigh
        depth = 0.6 * l_thigh + 0.25
        _sub(
            world,
            "geom",
            name="chair",
            type="box",
            material="furniture",
            pos=_v((-0.25 + depth / 2, 0.0, top / 2)),
            size=_v((depth / 2, 0.3, top / 2)),
            contype="0",
            conaffinity="2",
        )
    if scenario == "supine":
        _sub(
            world,
            "geom",
            name="bed",
            type="box",
            material="furniture",
            pos="0.2 0 0.25",
            size="1.2 0.45 0.25",
            contype="0",
            conaffinity="2",
        )
    return _xml_text(root)
