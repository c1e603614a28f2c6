"""A fixed-base MuJoCo model (MJCF text) equivalent to a ``therapy.kinematics.DHChain``.

One body per link, placed at the chain's *joint frame* i (z along the joint axis, origin on
it), so every joint is a hinge or slide on the body's own z axis at its origin. Each body's
inertial is the link's mass, centre of mass and inertia moved from D-H frame i into that
joint frame. Gravity is the chain's. Nothing else acts (no damping, armature, friction
loss, contacts), so ``mj_inverse`` on this model is the chain's rigid-body inverse dynamics.
Links without mass are merged into the next body with mass (one body, several joints:
MuJoCo composes them exactly as the chain does). A site ``<name>_tool`` marks the tool frame
and ``<name>_link<i>`` the D-H frame i of each link that carries a body.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np

from therapy.kinematics import DHChain

# MuJoCo refuses moving bodies whose mass or principal inertia is below mjMINVAL. Massless
# links are therefore merged into the next body with mass (MuJoCo composes several joints in
# one body exactly like a chain of massless bodies); a point mass, or massless links at the
# tip, get this floor on their principal moments (and mass), far below any test tolerance.
INERTIA_FLOOR = 1e-12


def _num(x: float) -> str:
    return repr(float(x)) if x != 0 else "0"


def _vec(v: np.ndarray) -> str:
    return " ".join(_num(x) for x in v)


def chain_to_mjcf(
    chain: DHChain,
    name: str,
    *,
    limits: bool = False,
    visuals: bool = True,
    timestep_s: float = 0.001,
) -> str:
    """MJCF (XML text) of ``chain`` as a fixed-base model called ``name``.

    ``limits=True`` writes each link's ``qlim`` as a limited joint range (constraint forces
    then appear at the limits; leave it off for a pure inverse-dynamics model). ``visuals``
    adds massless, non-colliding capsules between joint origins for viewing.
    """
    if not name or any(c.isspace() for c in name):
        raise ValueError(f"name must be a non-empty word, got {name!r}")
    f = chain.frames
    root = ET.Element("mujoco", model=name)
    ET.SubElement(root, "compiler", angle="radian", inertiafromgeom="false", autolimits="true")
    opt = ET.SubElement(
        root, "option", gravity=_vec(chain.gravity), timestep=_num(timestep_s), integrator="RK4"
    )
    ET.SubElement(opt, "flag", contact="disable", frictionloss="disable")
    world = ET.SubElement(root, "worldbody")
    # groups of link indices: massless links, then the massive link that carries them
    groups: list[list[int]] = [[]]
    for i in range(chain.n):
        groups[-1].append(i)
        if f.mass[i] > 0.0:
            groups.append([])
    if not groups[-1]:
        groups.pop()
    parent = world
    offset = np.eye(4)  # joint frame of the parent body's last link, in the parent body frame
    for gi, group in enumerate(groups):
        first = group[0]
        place = offset @ f.tree[first]
        body = ET.SubElement(
            parent,
            "body",
            name=f"{name}_body{gi + 1}",
            pos=_vec(place[:3, 3]),
            xyaxes=_vec(np.concatenate([place[:3, 0], place[:3, 1]])),
        )
        e = np.eye(4)  # joint frame of link i in this body's frame, at q = 0
        for i in group:
            if i != first:
                e = e @ f.tree[i]
            link = chain.links[i]
            jattr = {
                "name": f"{name}_{link.name or f'q{i + 1}'}",
                "type": "slide" if f.prismatic[i] else "hinge",
                "axis": _vec(e[:3, 2]),
                "pos": _vec(e[:3, 3]),
                "damping": "0",
                "armature": "0",
                "frictionloss": "0",
            }
            if limits and link.qlim is not None and all(map(math.isfinite, link.qlim)):
                jattr["range"] = _vec(np.asarray(link.qlim))
            ET.SubElement(body, "joint", jattr)
        last = group[-1]
        r = e[:3, :3]
        mass = float(f.mass[last])
        inertia = r @ f.inertia_j[last] @ r.T
        if mass <= 0.0:
            mass = INERTIA_FLOOR
        w, v = np.linalg.eigh(inertia)
        if w.min() < INERTIA_FLOOR:
            inertia = v @ np.diag(np.maximum(w, INERTIA_FLOOR)) @ v.T
        ET.SubElement(
            body,
            "inertial",
            pos=_vec(r @ f.com_j[last] + e[:3, 3]),
            mass=_num(mass),
            fullinertia=_vec(
                np.array(
                    [
                        inertia[0, 0],
                        inertia[1, 1],
                        inertia[2, 2],
                        inertia[0, 1],
                        inertia[0, 2],
                        inertia[1, 2],
                    ]
                )
            ),
        )
        site = e @ f.b[last]
        ET.SubElement(
            body,
            "site",
            name=f"{name}_link{last + 1}",
            pos=_vec(site[:3, 3]),
            xyaxes=_vec(np.concatenate([site[:3, 0], site[:3, 1]])),
            size="0.01",
        )
        if visuals:
            start = e[:3, 3]
            nxt = (e @ (f.tree[last + 1] if last + 1 < chain.n else f.tool))[:3, 3]
            if float(np.linalg.norm(nxt - start)) > 1e-6:
                ET.SubElement(
                    body,
                    "geom",
                    type="capsule",
                    fromto=_vec(np.concatenate([start, nxt])),
                    size="0.02",
                    contype="0",
                    conaffinity="0",
                    group="1",
                    rgba="0.6 0.7 0.9 1",
                )
        parent = body
        offset = e
    tool = offset @ f.tool
    ET.SubElement(
        parent,
        "site",
        name=f"{name}_tool",
        pos=_vec(tool[:3, 3]),
        xyaxes=_vec(np.concatenate([tool[:3, 0], tool[:3, 1]])),
        size="0.015",
    )
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")
