"""The control laws. All share `Controller`: ``reset()``, ``compute(state, ref, dt_s)``.

Per-joint arithmetic is vectorised; each ``compute`` writes into preallocated buffers.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from therapy.control._base import (
    Controller,
    ControlState,
    DynamicsModel,
    FloatArray,
    Reference,
    as_gain,
    clip_into,
)


class PID(Controller):
    """PID with conditional-integration anti-windup (and an integrator bound).

    The integrator of a joint only integrates while its output was not saturated last tick, or
    when the error would pull it out of saturation; ``i_limit_nm`` bounds ``ki·∫e`` besides.
    Optional gravity feed-forward from ``model``.
    """

    name = "pid"

    def __init__(
        self,
        tau_limit_nm: FloatArray,
        *,
        kp: float | FloatArray = 200.0,
        ki: float | FloatArray = 20.0,
        kd: float | FloatArray = 10.0,
        i_limit_nm: float | FloatArray | None = None,
        model: DynamicsModel | None = None,
    ) -> None:
        super().__init__(tau_limit_nm)
        n = self.n
        self.kp, self.ki, self.kd = as_gain(kp, n, "kp"), as_gain(ki, n, "ki"), as_gain(kd, n, "kd")
        self.i_limit_nm = (
            0.5 * self.tau_limit_nm if i_limit_nm is None else as_gain(i_limit_nm, n, "i_limit")
        )
        self.model = model
        self._integral = np.zeros(n)  # ki · ∫e, in N·m
        self._tmp = np.zeros(n)
        self._mask = np.zeros(n, dtype=bool)
        self._unsat = np.zeros(n, dtype=bool)
        self._k2 = np.stack([self.kp, self.kd])
        self._k2e = np.zeros((2, n))  # [Kp e; Kd ė]
        self._ki_dt = np.zeros(n)
        self._ki_dt_for = -1.0
        self._neg_i_limit = -self.i_limit_nm

    def reset(self) -> None:
        super().reset()
        self._integral.fill(0.0)
        self.saturated.fill(False)

    def compute(self, state: ControlState, ref: Reference, dt_s: float) -> FloatArray:
        self._errors(state, ref)
        e, tmp, mask, integral = self._e, self._tmp, self._mask, self._integral
        if dt_s != self._ki_dt_for:
            np.multiply(self.ki, dt_s, out=self._ki_dt)
            self._neg_i_limit = -self.i_limit_nm
            self._ki_dt_for = dt_s
        # integrate where unsaturated or where the error unwinds (sign(e) opposite to the push)
        np.multiply(e, self._tau, out=tmp)
        np.less(tmp, 0.0, out=mask)
        np.logical_not(self.saturated, out=self._unsat)
        np.logical_or(mask, self._unsat, out=mask)
        np.multiply(self._ki_dt, e, out=tmp)
        tmp *= mask
        integral += tmp
        clip_into(integral, self._neg_i_limit, self.i_limit_nm, out=integral)
        tau, k2e = self._tau, self._k2e
        np.multiply(self._k2, self._err, out=k2e)
        np.add(k2e[0], k2e[1], out=tau)
        tau += integral
        if self.model is not None:
            tau += self.model.gravity_torque(state.q_rad)
        return self._saturate()


class PDGravity(Controller):
    """PD + gravity compensation: τ = Kp e + Kd ė + G(q)."""

    name = "pd_gravity"

    def __init__(
        self,
        tau_limit_nm: FloatArray,
        model: DynamicsModel,
        *,
        kp: float | FloatArray = 300.0,
        kd: float | FloatArray = 20.0,
    ) -> None:
        super().__init__(tau_limit_nm)
        self.kp, self.kd = as_gain(kp, self.n, "kp"), as_gain(kd, self.n, "kd")
        self.model = model
        self._k2 = np.stack([self.kp, self.kd])
        self._k2e = np.zeros((2, self.n))  # [Kp e; Kd ė]
        self._kp_e, self._kd_ed = self._k2e[0], self._k2e[1]
        self._unclipped = np.zeros(self.n)  # the torque before the saturation

    # PD + gravity never reads its own saturation flags: they are made when asked for, from
    # the torque before the clip (the same flags as `Controller._saturate`, none of its cost)
    @property
    def saturated(self) -> NDArray[np.bool_]:
        """Joints whose last torque was clipped at the actuator limit (|τ| > limit)."""
        np.greater(np.absolute(self._unclipped), self.tau_limit_nm, out=self._saturated)
        return self._saturated

    @saturated.setter
    def saturated(self, value: NDArray[np.bool_]) -> None:
        self._saturated = value

    def compute(self, state: ControlState, ref: Reference, dt_s: float) -> FloatArray:
        self._errors(state, ref)
        tau = self._unclipped
        np.multiply(self._k2, self._err, out=self._k2e)
        np.add(self._kp_e, self._kd_ed, out=tau)
        tau += self.model.gravity_torque(state.q_rad)
        clip_into(tau, self._neg_limit, self.tau_limit_nm, out=self._tau)
        return self._tau


class ComputedTorque(Controller):
    """Computed torque (feedback linearisation, thesis 002 eq. 72).

    τ = M(q)(q̈_ref + Kd ė + Kp e) + C(q, q̇)q̇ + G(q), one inverse-dynamics call with the
    commanded acceleration (``model_at="state"``, the textbook law). 002's gains: Kp = 500,
    Kd = 10 on every joint. Joint friction is not in the model unless
    ``friction_compensation`` (002 tracks without it).

    Fast path: when the loop knows the coming reference it calls `prepare_block`, and the
    model is evaluated *at the reference* for the whole block in one vectorised call:
    τ = τ_ff(q_ref, q̇_ref, q̈_ref) + M(q_ref,0)·(Kd ė + Kp e) — the same law linearised about
    the reference (identical when tracking is exact), with M held over the block. The
    feedback is one product, [M·Kp | M·Kd]·[e; ė].
    """

    name = "computed_torque"

    def __init__(
        self,
        tau_limit_nm: FloatArray,
        model: DynamicsModel,
        *,
        kp: float | FloatArray = 500.0,
        kd: float | FloatArray = 10.0,
        friction_compensation: bool = False,
        model_at: str = "reference",
    ) -> None:
        super().__init__(tau_limit_nm)
        if model_at not in ("reference", "state"):
            raise ValueError(f"model_at must be 'reference' or 'state', got {model_at!r}")
        self.kp, self.kd = as_gain(kp, self.n, "kp"), as_gain(kd, self.n, "kd")
        self.model = model
        self.friction_compensation = friction_compensation
        self.model_at = model_at
        self._v = np.zeros(self.n)
        self._tmp = np.zeros(self.n)
        self._ff: FloatArray | None = None
        self._ff_rows = 0
        self._m = np.eye(self.n)
        self._mk = np.zeros((self.n, 2 * self.n))  # [M·Kp | M·Kd]
        self._err_flat = self._err.reshape(-1)  # a view: [e, ė]
        self._row = 0

    def reset(self) -> None:
        super().reset()
        self._ff = None
        self._ff_rows = 0

    @property
    def wants_block(self) -> bool:
        return self.model_at == "reference"

    def prepare_block(
        self,
        q_ref: FloatArray,
        qd_ref: FloatArray,
        qdd_ref: FloatArray,
        ff_nm: FloatArray | None = None,
        *,
        mass_matrix: FloatArray | None = None,
    ) -> None:
        """Feed-forward for the coming (T, n) references (``ff_nm`` if already known) and
        M(q_ref[0]) (``mass_matrix`` if already known)."""
        if ff_nm is None:
            ff_nm = self.feedforward_block(q_ref, qd_ref, qdd_ref)
        self._ff = ff_nm
        self._ff_rows = int(ff_nm.shape[0])
        m = self.model.mass_matrix(q_ref[0]) if mass_matrix is None else mass_matrix
        self._m = m
        np.multiply(m, self.kp, out=self._mk[:, : self.n])
        np.multiply(m, self.kd, out=self._mk[:, self.n :])
        self._row = 0

    def mass_matrices(self, q_ref: FloatArray) -> FloatArray:
        """M at each of the (T, n) references: (T, n, n) (for a table of references)."""
        m = np.asarray(self.model.mass_matrix(q_ref))
        if m.ndim == 3:
            return m
        return np.stack([np.asarray(self.model.mass_matrix(q)) for q in q_ref])

    def feedforward_block(
        self, q_ref: FloatArray, qd_ref: FloatArray, qdd_ref: FloatArray
    ) -> FloatArray:
        ff = self.model.inverse_dynamics(q_ref, qd_ref, qdd_ref)
        if self.friction_compensation:
            ff = ff + self.model.friction_torque(qd_ref)
        return np.asarray(ff)

    def drop_block(self) -> None:
        self._ff = None
        self._ff_rows = 0

    # the compiled tick's view (`sim.compiled_tick`): the block's arrays, used in place
    @property
    def feedforward(self) -> FloatArray | None:
        """The prepared block's feed-forward torques, (rows, n), or None."""
        return self._ff

    @property
    def feedforward_rows(self) -> int:
        return self._ff_rows

    @property
    def block_row(self) -> int:
        """The next row of the prepared block."""
        return self._row

    @block_row.setter
    def block_row(self, row: int) -> None:
        self._row = row

    def block_arrays(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(``[M·Kp | M·Kd]`` of the block, the torque output, the error buffer ``[e; ė]``):
        the arrays `compute` reads and writes, written in place by a compiled tick too."""
        return self._mk, self._tau, self._err

    def compute(self, state: ControlState, ref: Reference, dt_s: float) -> FloatArray:
        self._errors(state, ref)
        tau = self._tau
        row = self._row
        if row < self._ff_rows:
            np.dot(self._mk, self._err_flat, out=tau)  # M·(Kp e + Kd ė)
            tau += self._ff[row]  # type: ignore[index]
            self._row = row + 1
        else:
            v = self._v
            np.multiply(self.kp, self._e, out=v)
            np.multiply(self.kd, self._ed, out=self._tmp)
            v += self._tmp
            v += ref.qdd_rad_s2
            tau[:] = self.model.inverse_dynamics(state.q_rad, state.qd_rad_s, v)
            if self.friction_compensation:
                tau += self.model.friction_torque(ref.qd_rad_s)
        clip_into(tau, self._neg_limit, self.tau_limit_nm, out=tau)
        return tau


class SuperTwistingSMC(Controller):
    """Sliding mode with the super-twisting algorithm (continuous: no chattering torque).

    Sliding variable s = ė + λe. Commanded acceleration
    a = q̈_ref + λė + k1·√|s|·sign(s) + w,  ẇ = k2·sign(s);  τ = ID(q, q̇, a).
    With a disturbance acceleration bounded by L, k1 = 1.5√L and k2 = 1.1L converge in finite
    time (Levant). ``w`` is bounded by ``w_limit`` (anti-windup).
    """

    name = "smc_super_twisting"

    def __init__(
        self,
        tau_limit_nm: FloatArray,
        model: DynamicsModel,
        *,
        lam: float | FloatArray = 20.0,
        k1: float | FloatArray = 15.0,
        k2: float | FloatArray = 110.0,
        w_limit: float | FloatArray = 200.0,
    ) -> None:
        super().__init__(tau_limit_nm)
        n = self.n
        self.lam = as_gain(lam, n, "lam")
        self.k1, self.k2 = as_gain(k1, n, "k1"), as_gain(k2, n, "k2")
        self.w_limit = as_gain(w_limit, n, "w_limit")
        self.model = model
        self._s = np.zeros(n)
        self._w = np.zeros(n)
        self._a = np.zeros(n)
        self._tmp = np.zeros(n)

    def reset(self) -> None:
        super().reset()
        self._w.fill(0.0)

    def compute(self, state: ControlState, ref: Reference, dt_s: float) -> FloatArray:
        self._errors(state, ref)
        s, a, tmp = self._s, self._a, self._tmp
        np.multiply(self.lam, self._e, out=s)
        s += self._ed
        np.sign(s, out=tmp)
        self._w += self.k2 * tmp * dt_s
        np.clip(self._w, -self.w_limit, self.w_limit, out=self._w)
        np.abs(s, out=a)
        np.sqrt(a, out=a)
        a *= tmp
        a *= self.k1
        a += self._w
        np.multiply(self.lam, self._ed, out=tmp)
        a += tmp
        a += ref.qdd_rad_s2
        self._tau[:] = self.model.inverse_dynamics(state.q_rad, state.qd_rad_s, a)
        return self._saturate()


class DoublePI(Controller):
    """Paper 003's cascade: a position PI gives the speed set-point, a speed PI the torque.

    ω_set = q̇_ref + Kp_pos·e + Ki_pos·∫e  (003: Kp_pos 2–20, Ki_pos 0.15)
    τ = Kp_vel·(ω_set − q̇) + Ki_vel·∫(ω_set − q̇) [+ G(q) when a model is given]
    Both integrators use conditional integration (no windup while saturated).
    """

    name = "double_pi"

    def __init__(
        self,
        tau_limit_nm: FloatArray,
        *,
        kp_pos: float | FloatArray = 10.0,
        ki_pos: float | FloatArray = 0.15,
        kp_vel: float | FloatArray = 30.0,
        ki_vel: float | FloatArray = 100.0,
        model: DynamicsModel | None = None,
    ) -> None:
        super().__init__(tau_limit_nm)
        n = self.n
        self.kp_pos, self.ki_pos = as_gain(kp_pos, n, "kp_pos"), as_gain(ki_pos, n, "ki_pos")
        self.kp_vel, self.ki_vel = as_gain(kp_vel, n, "kp_vel"), as_gain(ki_vel, n, "ki_vel")
        self.model = model
        self._ie = np.zeros(n)  # ∫e (rad·s)
        self._iv = np.zeros(n)  # Ki_vel·∫(ω error), N·m
        self._wset = np.zeros(n)
        self._tmp = np.zeros(n)
        self._mask = np.zeros(n, dtype=bool)

    def reset(self) -> None:
        super().reset()
        self._ie.fill(0.0)
        self._iv.fill(0.0)
        self.saturated.fill(False)

    def compute(self, state: ControlState, ref: Reference, dt_s: float) -> FloatArray:
        self._errors(state, ref)
        e, tmp, mask, wset = self._e, self._tmp, self._mask, self._wset
        np.logical_not(self.saturated, out=mask)
        self._ie += e * dt_s * mask
        np.multiply(self.kp_pos, e, out=wset)
        wset += self.ki_pos * self._ie
        wset += ref.qd_rad_s
        np.subtract(wset, state.qd_rad_s, out=tmp)  # speed error
        self._iv += self.ki_vel * tmp * dt_s * mask
        np.clip(self._iv, -self.tau_limit_nm, self.tau_limit_nm, out=self._iv)
        tau = self._tau
        np.multiply(self.kp_vel, tmp, out=tau)
        tau += self._iv
        if self.model is not None:
            tau += self.model.gravity_torque(state.q_rad)
        return self._saturate()


class Impedance(Controller):
    """Joint impedance: τ = K(q_ref − q) + B(q̇_ref − q̇) [+ G(q)]: a virtual spring-damper.

    Low K lets the patient deviate (interaction control); with a model, gravity is compensated
    so the spring acts about the reference, not about the sagging pose.
    """

    name = "impedance"

    def __init__(
        self,
        tau_limit_nm: FloatArray,
        *,
        stiffness_nm_per_rad: float | FloatArray = 50.0,
        damping_nm_s_per_rad: float | FloatArray = 2.0,
        model: DynamicsModel | None = None,
    ) -> None:
        super().__init__(tau_limit_nm)
        self.k = as_gain(stiffness_nm_per_rad, self.n, "stiffness_nm_per_rad")
        self.b = as_gain(damping_nm_s_per_rad, self.n, "damping_nm_s_per_rad")
        self.model = model
        self._tmp = np.zeros(self.n)

    def compute(self, state: ControlState, ref: Reference, dt_s: float) -> FloatArray:
        self._errors(state, ref)
        tau = self._tau
        np.multiply(self.k, self._e, out=tau)
        np.multiply(self.b, self._ed, out=self._tmp)
        tau += self._tmp
        if self.model is not None:
            tau += self.model.gravity_torque(state.q_rad)
        return self._saturate()
