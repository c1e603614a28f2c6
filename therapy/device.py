"""The one interface every exoskeleton implements: the MuJoCo simulation and real drives alike.

Joint names carry the side: ``left_hip_flexion``, ``right_knee_flexion``. Angles are radians,
clinical sign convention (hip flexion, knee flexion and ankle dorsiflexion positive), zero in
the anatomical standing pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import TracebackType
from typing import Protocol, TypeVar, runtime_checkable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
_Self = TypeVar("_Self", bound="SafeContext")

#: Order of the plantar taxels in ``DeviceState.plantar_n`` (per foot).
TAXEL_NAMES: tuple[str, ...] = (
    "heel",
    "midfoot_medial",
    "midfoot_lateral",
    "met1",
    "met5",
    "hallux",
)
FOOT_NAMES: tuple[str, str] = ("left", "right")


@dataclass(frozen=True)
class FaultEvent:
    """A fault seen by a device or the safety supervisor; recorded in the session."""

    code: str  # e.g. "joint_limit", "torque_limit", "heartbeat_lost", "nan_state", "estop"
    message: str
    t_s: float
    joint: str | None = None
    value: float | None = None
    limit: float | None = None


@dataclass(slots=True)  # slots: built every control tick (a cheaper __init__), fixed fields
class DeviceState:
    """One sample of everything the device measures. Arrays are float64."""

    t_s: float
    joint_names: tuple[str, ...]
    q_rad: FloatArray
    qd_rad_s: FloatArray
    tau_nm: FloatArray  # applied device torque per joint in joint_names (0 where unactuated)
    plantar_n: FloatArray = field(default_factory=lambda: np.zeros((2, len(TAXEL_NAMES))))
    grf_n: FloatArray = field(default_factory=lambda: np.zeros(2))
    cop_m: FloatArray = field(default_factory=lambda: np.zeros((2, 2)))  # (foot, [x fwd, y lat])
    harness_n: float = 0.0
    tau_patient_nm: FloatArray | None = None  # the (simulated) patient's own torque, if known
    faults: tuple[FaultEvent, ...] = ()


class SafeContext:
    """The context-manager half of an ``ExoDevice``, shared by every implementation.

    ``with device:`` starts it; leaving the block (normally or by an exception) e-stops it and
    then closes it, so the actuators are always left safe.
    """

    def start(self) -> None:
        raise NotImplementedError

    def estop(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self: _Self) -> _Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            self.estop()
        finally:
            self.close()


@runtime_checkable
class ExoDevice(Protocol):
    """An exoskeleton: simulated (``sim.SimulatedExo``) or real (``hardware.canopen``)."""

    @property
    def joint_names(self) -> tuple[str, ...]: ...

    @property
    def actuated_joint_names(self) -> tuple[str, ...]: ...

    @property
    def dt_s(self) -> float: ...

    def start(self) -> None: ...

    def read(self) -> DeviceState: ...

    def command(self, torque_nm: FloatArray) -> None:
        """Torque per actuated joint (order of ``actuated_joint_names``), applied next advance."""
        ...

    def advance(self) -> None:
        """Simulator: step one control period. Hardware: wait for the next cycle."""
        ...

    def estop(self) -> None:
        """Make the actuators safe at once (torque off / quick stop)."""
        ...

    def close(self) -> None: ...

    def __enter__(self) -> ExoDevice: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...
