"""Rigid-body dynamics of D-H chains: Newton–Euler, mass matrix, Coriolis, forward dynamics.

Free functions take the static model first (``rnea(chain, q, qd, qdd)``, Pinocchio style);
``DHChain`` exposes them as thin methods. ``therapy.dynamics.lagrange`` holds the papers'
closed-form Lagrange models, derived afresh, against which RNEA is tested.
"""

from therapy.dynamics._rnea import (
    bias_torque,
    coriolis_matrix,
    forward_dynamics,
    gravity_torque,
    kinetic_energy,
    mass_matrix,
    mass_matrix_derivative,
    potential_energy,
    rnea,
    tool_wrench_torque,
)

inverse_dynamics = rnea

__all__ = [
    "bias_torque",
    "coriolis_matrix",
    "forward_dynamics",
    "gravity_torque",
    "inverse_dynamics",
    "kinetic_energy",
    "mass_matrix",
    "mass_matrix_derivative",
    "potential_energy",
    "rnea",
    "tool_wrench_torque",
]
