"""Joint friction: paper 002's static Stribeck + Coulomb + viscous model and a dynamic LuGre model.

Static model, paper 002 eqs. (56)–(58) (decoded in the seeds README; the same form as
Simscape's Rotational Friction block)::

    T(ω) = √(2e)·(T_brk − T_C)·exp(−(ω/ω_St)²)·(ω/ω_St) + T_C·tanh(ω/ω_Coul) + f·ω
    ω_St = ω_brk·√2,   ω_Coul = ω_brk/10

The Stribeck term peaks exactly at ω = ω_brk with value T_brk − T_C, so the friction torque is
≈ T_brk (+ f·ω_brk) at the breakaway speed: the "peak at the breakaway". The curve is smooth and
odd in ω (T(0) = 0), so it can be integrated without a stick/slip switch.

Dynamic model: LuGre (Canudas de Wit et al., 1995), bristle state z per joint::

    ż = ω − σ₀·|ω|·z / g(ω),   g(ω) = T_C + (T_brk − T_C)·exp(−(ω/ω_St)²)
    T = σ₀·z + σ₁·ż + f·ω

At constant speed z settles to sign(ω)·g(ω)/σ₀, so T_ss(ω) = sign(ω)·g(ω) + f·ω: the same
Coulomb level, breakaway level and viscous slope as the static model (the two Stribeck dips
differ in shape only below ≈ 4·ω_brk). ``step`` integrates ż exactly for ω held over the step
(the ODE is linear in z then), so it is stable at any dt however stiff σ₀ is.

Both classes are vectorised over joints: parameters and speeds are arrays of shape (n,).
Torques are friction torques (they oppose motion: subtract them from the drive torque).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

_SQRT_2E = math.sqrt(2.0 * math.e)


@dataclass(frozen=True)
class FrictionParams:
    """Friction of one joint (joint side, after the gearbox)."""

    breakaway_torque_nm: float
    coulomb_torque_nm: float
    viscous_nm_s_per_rad: float
    breakaway_speed_rad_s: float
    lugre_sigma0_nm_per_rad: float = 1.0e4  # bristle stiffness
    lugre_sigma1_nm_s_per_rad: float = 30.0  # bristle damping

    def __post_init__(self) -> None:
        for name in (
            "breakaway_torque_nm",
            "coulomb_torque_nm",
            "viscous_nm_s_per_rad",
            "lugre_sigma0_nm_per_rad",
            "lugre_sigma1_nm_s_per_rad",
        ):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0.0:
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if not math.isfinite(self.breakaway_speed_rad_s) or self.breakaway_speed_rad_s <= 0.0:
            raise ValueError(
                f"breakaway_speed_rad_s must be > 0, got {self.breakaway_speed_rad_s!r}"
            )
        if self.coulomb_torque_nm > self.breakaway_torque_nm:
            raise ValueError(
                "coulomb_torque_nm must not exceed breakaway_torque_nm "
                f"({self.coulomb_torque_nm} > {self.breakaway_torque_nm})"
            )

    @staticmethod
    def none() -> FrictionParams:
        """A frictionless joint."""
        return FrictionParams(0.0, 0.0, 0.0, 1.0)


def _stack(params: FrictionParams | Sequence[FrictionParams]) -> tuple[FloatArray, ...]:
    plist = [params] if isinstance(params, FrictionParams) else list(params)
    if not plist:
        raise ValueError("params must name at least one joint")
    cols = zip(
        *(
            (
                p.breakaway_torque_nm,
                p.coulomb_torque_nm,
                p.viscous_nm_s_per_rad,
                p.breakaway_speed_rad_s,
                p.lugre_sigma0_nm_per_rad,
                p.lugre_sigma1_nm_s_per_rad,
            )
            for p in plist
        ),
        strict=True,
    )
    arrays = tuple(np.asarray(c, dtype=np.float64) for c in cols)
    if isinstance(params, FrictionParams):  # one joint: scalar (0-d) parameters and state
        arrays = tuple(a.reshape(()) for a in arrays)
    return arrays


class StribeckFriction:
    """Paper 002's static model (56)–(58), vectorised over joints."""

    def __init__(self, params: FrictionParams | Sequence[FrictionParams]) -> None:
        self.t_brk, self.t_c, self.f, self.w_brk, _, _ = _stack(params)
        self.w_st = self.w_brk * math.sqrt(2.0)
        self.w_coul = self.w_brk / 10.0

    @property
    def n(self) -> int:
        return int(self.t_brk.size)

    def torque_nm(self, qd_rad_s: ArrayLike) -> FloatArray:
        """Friction torque for joint speeds of shape (n,) or (T, n)."""
        w = np.asarray(qd_rad_s, dtype=np.float64)
        x = w / self.w_st
        return (
            _SQRT_2E * (self.t_brk - self.t_c) * np.exp(-(x**2)) * x
            + self.t_c * np.tanh(w / self.w_coul)
            + self.f * w
        )


class LuGreFriction:
    """Dynamic LuGre friction with a bristle state ``z`` per joint (rad)."""

    def __init__(self, params: FrictionParams | Sequence[FrictionParams]) -> None:
        self.t_brk, self.t_c, self.f, self.w_brk, self.sigma0, self.sigma1 = _stack(params)
        if np.any(self.sigma0 <= 0.0):
            raise ValueError("lugre_sigma0_nm_per_rad must be > 0 for the LuGre model")
        self.w_st = self.w_brk * math.sqrt(2.0)
        self.z = np.zeros_like(self.t_brk)

    @property
    def n(self) -> int:
        return int(self.t_brk.size)

    def reset(self) -> None:
        self.z = np.zeros_like(self.t_brk)

    def g_nm(self, qd_rad_s: ArrayLike) -> FloatArray:
        """The Stribeck curve g(ω) ≥ T_C (N·m): the steady sliding friction without viscosity."""
        w = np.asarray(qd_rad_s, dtype=np.float64)
        return self.t_c + (self.t_brk - self.t_c) * np.exp(-((w / self.w_st) ** 2))

    def steady_state_torque_nm(self, qd_rad_s: ArrayLike) -> FloatArray:
        w = np.asarray(qd_rad_s, dtype=np.float64)
        return np.sign(w) * self.g_nm(w) + self.f * w

    def step(self, qd_rad_s: ArrayLike, dt_s: float) -> FloatArray:
        """Advance z over ``dt_s`` at joint speed ``qd_rad_s`` (held); return the torque."""
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        w = np.broadcast_to(np.asarray(qd_rad_s, dtype=np.float64), self.z.shape)
        g = np.maximum(self.g_nm(w), 1e-12)
        rate = self.sigma0 * np.abs(w) / g  # ż = w − rate·z
        moving = rate > 0.0
        decay = np.exp(-rate * dt_s)
        z_ss = np.where(moving, w / np.where(moving, rate, 1.0), 0.0)
        self.z = np.where(moving, z_ss + (self.z - z_ss) * decay, self.z + w * dt_s)
        zdot = w - rate * self.z
        return self.sigma0 * self.z + self.sigma1 * zdot + self.f * w
