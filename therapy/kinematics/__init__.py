"""D-H kinematics: links, chains, forward kinematics, Jacobians and inverse kinematics.

``DHChain`` is the static model; dynamics live in ``therapy.dynamics`` and are reachable as
thin methods on the chain (``chain.inverse_dynamics(...)``).
"""

from therapy.kinematics._chain import (
    Convention,
    DHChain,
    DHLink,
    JointKind,
    rot_x,
    rot_z,
    trans,
)
from therapy.kinematics._ik import (
    IKError,
    IKResult,
    ik_dls,
    leg4dof_ik,
    planar_2link_fk,
    planar_2link_ik,
    planar_3link_ik,
    rotation_error,
)

__all__ = [
    "Convention",
    "DHChain",
    "DHLink",
    "IKError",
    "IKResult",
    "JointKind",
    "ik_dls",
    "leg4dof_ik",
    "planar_2link_fk",
    "planar_2link_ik",
    "planar_3link_ik",
    "rot_x",
    "rot_z",
    "rotation_error",
    "trans",
]
