"""EXO_DEVICE picks the session's ExoDevice in exactly one place: device_factory."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import SecretStr

from backend.config import Settings
from backend.services.device_factory import DEVICE_BACKENDS, make_device
from backend.services.runner import make_runner
from therapy.device import ExoDevice

PATIENT = {"height_m": 1.72, "mass_kg": 70.0, "affected_side": "right"}


@pytest.mark.parametrize("backend", ["sim", "canopen-emulated"])
def test_each_backend_builds_a_working_exo_device(backend: str) -> None:
    device = make_device(backend, profile="treadmill-3dof", patient=PATIENT, seed=3)
    assert isinstance(device, ExoDevice)
    with device:  # __enter__ starts it
        state = device.read()
        assert state.joint_names == device.joint_names
        device.command(np.zeros(len(device.actuated_joint_names)))
        device.advance()
        later = device.read()
        assert later.t_s == pytest.approx(state.t_s + device.dt_s)
        assert np.all(np.isfinite(later.q_rad))
        device.estop()


def test_unknown_backends_are_refused_with_the_setting_named() -> None:
    assert DEVICE_BACKENDS == ("sim", "canopen-emulated", "canopen")
    with pytest.raises(ValueError, match="EXO_DEVICE"):
        make_device("warp-drive", profile="treadmill-3dof", patient=PATIENT)
    settings = Settings(secret_key=SecretStr("k" * 40), device="warp-drive")
    with pytest.raises(ValueError, match="EXO_DEVICE"):
        make_runner(settings)
