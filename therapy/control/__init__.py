"""Joint controllers behind one interface, and the device model they use.

``make_controller(name, tau_limit_nm, model=..., gains=...)`` builds one by name; gains come from
the device profile (``profile.gains[name]``) and may be given per leg (tiled to both legs).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from therapy.control._base import (
    Controller,
    ControlState,
    DynamicsModel,
    FloatArray,
    Reference,
    as_gain,
)
from therapy.control.laws import (
    PID,
    ComputedTorque,
    DoublePI,
    Impedance,
    PDGravity,
    SuperTwistingSMC,
)
from therapy.control.model import DeviceModel, device_model

CONTROLLERS: dict[str, type[Controller]] = {
    "pid": PID,
    "pd_gravity": PDGravity,
    "computed_torque": ComputedTorque,
    "smc_super_twisting": SuperTwistingSMC,
    "double_pi": DoublePI,
    "impedance": Impedance,
}
#: Controllers that cannot run without a dynamics model.
NEEDS_MODEL: frozenset[str] = frozenset({"pd_gravity", "computed_torque", "smc_super_twisting"})


def make_controller(
    name: str,
    tau_limit_nm: FloatArray,
    *,
    model: DynamicsModel | None = None,
    gains: Mapping[str, Any] | None = None,
) -> Controller:
    """A controller by name. ``gains`` values: scalar, per actuated joint, or per leg (tiled)."""
    if name not in CONTROLLERS:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {name!r}")
    cls = CONTROLLERS[name]
    n = int(np.asarray(tau_limit_nm).size)
    kwargs: dict[str, Any] = {}
    for key, value in dict(gains or {}).items():
        if isinstance(value, bool) or key == "friction_compensation":
            kwargs[key] = bool(value)
            continue
        if isinstance(value, str):
            kwargs[key] = value
            continue
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim == 1 and arr.size not in (n, 1) and n % arr.size == 0:
            arr = np.tile(arr, n // arr.size)
        kwargs[key] = as_gain(arr, n, key) if arr.ndim else float(arr)
    if name in NEEDS_MODEL:
        if model is None:
            raise ValueError(f"controller {name} needs a dynamics model")
        kwargs["model"] = model
    elif model is not None and name in ("pid", "double_pi", "impedance"):
        kwargs.setdefault("model", model)
    try:
        return cls(np.asarray(tau_limit_nm, dtype=np.float64), **kwargs)
    except TypeError as exc:  # unknown gain name
        raise ValueError(f"bad gains for controller {name}: {exc}") from None


__all__ = [
    "CONTROLLERS",
    "NEEDS_MODEL",
    "PID",
    "ComputedTorque",
    "ControlState",
    "Controller",
    "DeviceModel",
    "DoublePI",
    "DynamicsModel",
    "Impedance",
    "PDGravity",
    "Reference",
    "SuperTwistingSMC",
    "device_model",
    "make_controller",
]
