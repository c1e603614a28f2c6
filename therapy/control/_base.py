"""The controller interface and the rigid-body model it may use.

A controller maps the measured state and a reference to joint torques for the *actuated*
joints. ``compute`` returns a view of the controller's own output buffer (no allocation per
tick); copy it if you keep it past the next call. Output is always saturated at
``tau_limit_nm`` (the actuator peak torque at the joint).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

try:
    from numpy._core import umath as _umath
except ImportError:  # pragma: no cover - numpy < 2
    from numpy.core import umath as _umath  # type: ignore[no-redef]

#: The clip ufunc itself, ``clip_into(x, lo, hi, out=...)``: one call where np.clip's Python
#: wrapper costs ~1.5 µs, or np.minimum + np.maximum two (same result for lo ≤ hi:
#: min(max(x, lo), hi); a NaN stays NaN).
clip_into: np.ufunc = vars(_umath)["clip"]


@dataclass
class ControlState:
    """Measured state of the actuated joints (rad, rad/s), refreshed in place each tick.

    ``stacked``, when set, is a (2, n) array whose rows *are* ``q_rad`` and ``qd_rad_s`` (the
    same memory), so that a controller computes both errors in one operation. `zeros` makes
    such a state; whoever rebinds ``q_rad`` or ``qd_rad_s`` must set ``stacked`` to None.
    """

    q_rad: FloatArray
    qd_rad_s: FloatArray
    t_s: float = 0.0
    stacked: FloatArray | None = field(default=None, repr=False, compare=False)

    @classmethod
    def zeros(cls, n: int) -> ControlState:
        x = np.zeros((2, n))
        return cls(x[0], x[1], stacked=x)

    @classmethod
    def on(cls, stacked: FloatArray) -> ControlState:
        """A state whose rows are those of ``stacked`` (2, n) (a view: written in place)."""
        return cls(stacked[0], stacked[1], stacked=stacked)


@dataclass
class Reference:
    """Reference angle, velocity and acceleration of the actuated joints.

    ``stacked``, when set, is a (3, n) array whose rows *are* ``q_rad``, ``qd_rad_s`` and
    ``qdd_rad_s2`` (``q_qd`` its first two rows), like `ControlState.stacked`.
    """

    q_rad: FloatArray
    qd_rad_s: FloatArray
    qdd_rad_s2: FloatArray = field(default_factory=lambda: np.zeros(0))
    stacked: FloatArray | None = field(default=None, repr=False, compare=False)
    q_qd: FloatArray | None = field(default=None, repr=False, compare=False)

    @classmethod
    def zeros(cls, n: int) -> Reference:
        return cls.on(np.zeros((3, n)))

    @classmethod
    def on(cls, stacked: FloatArray) -> Reference:
        """A reference whose rows are those of ``stacked`` (3, n) (a view: written in place)."""
        return cls(stacked[0], stacked[1], stacked[2], stacked=stacked, q_qd=stacked[:2])


@runtime_checkable
class DynamicsModel(Protocol):
    """Rigid-body model over the actuated joints (``therapy.control.model.DeviceModel``)."""

    @property
    def n(self) -> int: ...

    def gravity_torque(self, q_rad: FloatArray) -> FloatArray: ...

    def inverse_dynamics(
        self, q_rad: FloatArray, qd_rad_s: FloatArray, qdd_rad_s2: FloatArray
    ) -> FloatArray: ...

    def mass_matrix(self, q_rad: FloatArray) -> FloatArray: ...

    def friction_torque(self, qd_rad_s: FloatArray) -> FloatArray: ...


class Controller:
    """Base: ``reset()``, ``compute(state, reference, dt_s) -> torque``; saturation built in."""

    name: str = "controller"

    def __init__(self, tau_limit_nm: FloatArray) -> None:
        lim = np.asarray(tau_limit_nm, dtype=np.float64).copy()
        if lim.ndim != 1 or not np.all(np.isfinite(lim)) or np.any(lim < 0):
            raise ValueError("tau_limit_nm must be a finite, non-negative vector")
        self.n = lim.size
        self.tau_limit_nm = lim
        self._neg_limit = -lim
        self._tau = np.zeros(self.n)
        self._err = np.zeros((2, self.n))  # [e; ė], rows are _e and _ed
        self._e = self._err[0]
        self._ed = self._err[1]
        self.saturated = np.zeros(self.n, dtype=bool)
        self._abs = np.zeros(self.n)

    def reset(self) -> None:
        """Forget integrators and filters (call when the loop (re)starts or the mode changes)."""
        self._tau.fill(0.0)

    def compute(self, state: ControlState, ref: Reference, dt_s: float) -> FloatArray:
        raise NotImplementedError

    def _errors(self, state: ControlState, ref: Reference) -> None:
        x, r = state.stacked, ref.q_qd
        if x is not None and r is not None:  # both errors in one operation
            np.subtract(r, x, out=self._err)
        else:
            np.subtract(ref.q_rad, state.q_rad, out=self._e)
            np.subtract(ref.qd_rad_s, state.qd_rad_s, out=self._ed)

    def _saturate(self) -> FloatArray:
        """Clip the output at the actuator limits (a NaN stays NaN: the supervisor stops)."""
        tau = self._tau
        np.absolute(tau, out=self._abs)
        np.greater(self._abs, self.tau_limit_nm, out=self.saturated)
        clip_into(tau, self._neg_limit, self.tau_limit_nm, out=tau)
        return tau


def as_gain(value: float | FloatArray | list[float], n: int, name: str) -> FloatArray:
    """A gain given as scalar or per joint → (n,) float array; finite and ≥ 0 or ValueError."""
    g = np.asarray(value, dtype=np.float64)
    if g.ndim == 0:
        g = np.full(n, float(g))
    if g.shape != (n,):
        raise ValueError(f"gain {name} must be a scalar or {n} values, got shape {g.shape}")
    if not np.all(np.isfinite(g)) or np.any(g < 0):
        raise ValueError(f"gain {name} must be finite and non-negative")
    return g.copy()
