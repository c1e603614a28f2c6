"""The one interface every exoskeleton implements: the MuJoCo simulation and real drives alike.

Joint names carry the side: ``left_hip_flexion``, ``right_knee_flexion``. Angles are radians,
clinical sign convention (hip flexion, knee flexion and ankle dorsiflexion positive), zero in
the anatomical standing pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Protocol, TypeVar, runtime_checkable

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
#: Where each taxel sits on the sole: (forward of the ankle, as a fraction of the foot's length;
#: toward the medial edge, as a fraction of its width). The simulator places its touch sensors
#: here and the 3D view draws the pressure map from the same points.
TAXEL_LAYOUT_FRAC: dict[str, tuple[float, float]] = {
    "heel": (-0.14, 0.0),
    "midfoot_medial": (0.22, 0.22),
    "midfoot_lateral": (0.22, -0.30),
    "met1": (0.50, 0.30),
    "met5": (0.44, -0.34),
    "hallux": (0.68, 0.22),
}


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
    #: patient-on-device torque per joint measured by cuff sensors; None where the device has
    #: none (the engine then records the patient's own torque, or NaN when that is unknown)
    tau_interaction_nm: FloatArray | None = None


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


# ------------------------------------------------------------------------------------------
# Optional capabilities: what some devices offer beyond ExoDevice. The engine checks them with
# isinstance (runtime_checkable protocols), never by looking for private names.
# ------------------------------------------------------------------------------------------


@runtime_checkable
class BeltDevice(Protocol):
    """A device with a treadmill belt that the session's pause, resume and stops move."""

    def stop_belt(self, stop_time_s: float) -> None:
        """Brake the belt to rest over ``stop_time_s`` (the joints' deceleration ramp)."""
        ...

    def set_belt_rate(self, rate: float, ramp_s: float) -> None:
        """Scale the belt's speed to ``rate`` (0 paused, 1 running) over ``ramp_s``."""
        ...


@runtime_checkable
class HarnessDevice(Protocol):
    """A device with a body-weight-support harness."""

    @property
    def harness_force_n(self) -> float:
        """The harness's upward force on the pelvis now, N (0 without support)."""
        ...


@runtime_checkable
class InteractionTorqueSensor(Protocol):
    """A device that measures the patient-on-device torque (cuff force sensors): its
    `DeviceState.tau_interaction_nm` is set every read."""

    @property
    def measures_interaction_torque(self) -> bool: ...


class FastTicks(Protocol):
    """A device's compiled stretch of ticks (`CompiledTickProvider`): the same ticks as the
    engine's Python tick (tested equal), many at a time, where they are covered."""

    ticks_compiled: int

    def run(self, rows: FloatArray, lateness_s: FloatArray) -> int:
        """Up to ``len(rows)`` ticks, each writing its telemetry row; how many ran (0: the
        next tick is the Python tick's)."""
        ...

    def run_one(self, row_2d: FloatArray, lateness_s: float) -> bool:
        """One tick into a (1, columns) row: whether it ran."""
        ...


@runtime_checkable
class CompiledTickProvider(Protocol):
    """A device that can run the control tick together with its own read/command/advance in
    compiled code (the simulator: `sim.compiled_tick`)."""

    def compiled_ticks(self, kernel: Any) -> FastTicks | None:
        """The compiled stretch for this session's kernel (built and compiled now), or None
        where it does not cover the session: every tick then runs in Python."""
        ...
