"""Every device in the hemiplegic setting (one leg driven, the other the patient's own):
mirror therapy plans, builds and runs — the control model covers the driven leg only."""

from __future__ import annotations

import numpy as np
import pytest

from therapy.devices import list_devices

sim = pytest.importorskip("sim")


@pytest.mark.parametrize("device", list_devices())
def test_mirror_runs_on_every_device_in_the_hemiplegic_setting(device: str) -> None:
    from backend.services.headless import normalise_plan, run_plan

    spec = normalise_plan(
        {
            "device": device, "scenario": "hemiplegic", "mode": "mirror", "trajectory": "gait",
            "speed": "VerySlow", "duration_s": 3.0, "seed": 0,
            "patient": {"height_m": 1.70, "mass_kg": 70.0, "affected_side": "left"},
        }
    )  # fmt: skip
    cols, report, res = run_plan(spec)
    assert res.status == "completed", (res.status, res.events[:3])
    driven = [c[len("tau_device_nm.") :] for c in cols if c.startswith("tau_device_nm.")]
    torque = np.stack([cols[f"tau_device_nm.{j}"] for j in driven], axis=1)
    active = [j for j, col in zip(driven, torque.T, strict=True) if np.any(col != 0.0)]
    # only the affected (left) leg is driven; the healthy leg is the mirror's source
    assert active and all(j.startswith("left_") for j in active), active
