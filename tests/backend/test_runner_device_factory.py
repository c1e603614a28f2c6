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


@pytest.mark.parametrize(
    ("backend", "profile"),
    [
        ("sim", "treadmill-3dof"),
        ("canopen-emulated", "treadmill-3dof"),
        ("nodh-serial-emulated", "hemiplegic-2dof"),
    ],
)
def test_each_backend_builds_a_working_exo_device(backend: str, profile: str) -> None:
    device = make_device(backend, profile=profile, patient=PATIENT, seed=3)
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
    assert DEVICE_BACKENDS == (
        "sim",
        "canopen-emulated",
        "canopen",
        "nodh-serial-emulated",
        "nodh-serial",
    )
    with pytest.raises(ValueError, match="EXO_DEVICE") as err:
        make_device("warp-drive", profile="treadmill-3dof", patient=PATIENT)
    assert "warp-drive" in str(err.value)
    assert all(name in str(err.value) for name in DEVICE_BACKENDS)  # the valid ones listed
    settings = Settings(secret_key=SecretStr("k" * 40), device="warp-drive")
    with pytest.raises(ValueError, match="EXO_DEVICE"):
        make_runner(settings)


@pytest.mark.parametrize("backend", ["nodh-serial", "nodh-serial-emulated"])
def test_nodh_serial_refuses_a_profile_the_board_cannot_drive(backend: str) -> None:
    with pytest.raises(ValueError, match="hemiplegic-2dof"):
        make_device(backend, profile="treadmill-3dof", patient=PATIENT)


def test_nodh_serial_settings_come_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """EXO_NODH_PORT names the board's serial device; nothing is opened until start()."""
    from hardware.nodh_serial import NodhSerialExo

    monkeypatch.setenv("EXO_NODH_PORT", "/dev/ttyUSB7")
    monkeypatch.setenv("EXO_NODH_REPLY_TIMEOUT_MS", "15")
    device = make_device("nodh-serial", profile="hemiplegic-2dof", patient=PATIENT)
    assert isinstance(device, NodhSerialExo) and isinstance(device, ExoDevice)
    assert device.port == "/dev/ttyUSB7" and device.reply_timeout_s == pytest.approx(0.015)
    assert device.actuated_joint_names == ("right_hip_flexion", "right_knee_flexion")
    assert device.patient_mass_kg == pytest.approx(70.0)
    monkeypatch.setenv("EXO_NODH_REPLY_TIMEOUT_MS", "0")
    with pytest.raises(ValueError, match="reply_timeout_ms"):
        make_device("nodh-serial", profile="hemiplegic-2dof", patient=PATIENT)
