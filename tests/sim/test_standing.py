"""Quiet standing: the feet carry the weight (less the harness); the CoP sits under the CoM."""

from __future__ import annotations

import numpy as np
import pytest

import sim
from therapy.devices import load_device

PATIENT = {"height_m": 1.70, "mass_kg": 70.0}
G = 9.81


def _expected_weight_n(device: str, back_load_kg: float = 0.0) -> float:
    """Patient + device from the profile's data, not from the model."""
    p = load_device(device)
    exo_kg = 2.0 * sum(p.exo_link_mass_kg.get(s, 0.0) for s in ("thigh", "shank", "foot"))
    exo_kg += p.exo_link_mass_kg.get("pelvis", 0.0)
    return (PATIENT["mass_kg"] + exo_kg + back_load_kg) * G


def _stand(exo: sim.SimulatedExo, settle_s: float = 1.5, window_s: float = 0.5) -> dict:
    zero = np.zeros(len(exo.actuated_joint_names))
    exo.start()
    grf, harness, cop_world, com, assist = [], [], [], [], []
    for i in range(int((settle_s + window_s) / exo.dt_s)):
        exo.command(zero)
        exo.advance()
        if i * exo.dt_s >= settle_s:
            s = exo.read()
            grf.append(s.grf_n.copy())
            harness.append(s.harness_n)
            # both feet's CoPs (foot frames) to world, weighted by their forces
            pts = []
            for f, side in enumerate(("left", "right")):
                pos, rot = exo.foot_pose(side)
                pts.append(pos + rot @ np.array([s.cop_m[f, 0], s.cop_m[f, 1], 0.0]))
            cop_world.append((s.grf_n[0] * pts[0] + s.grf_n[1] * pts[1]) / s.grf_n.sum())
            com.append(exo.com_m())
            assist.append(exo.data.xfrc_applied[exo.model.body("pelvis").id, 3:5].copy())
    return {
        "grf": np.array(grf),
        "harness": np.array(harness),
        "cop_world": np.array(cop_world),
        "com": np.array(com),
        "assist": np.array(assist),
        "cop_foot": s.cop_m,
    }


@pytest.mark.parametrize("device", ["full-7dof", "treadmill-3dof", "loadcarry-2dof"])
def test_feet_carry_patient_plus_device(device: str) -> None:
    exo = sim.SimulatedExo(device, PATIENT, "overground")
    r = _stand(exo)
    total = r["grf"].sum(axis=1)
    assert total.mean() == pytest.approx(_expected_weight_n(device), rel=0.05)
    assert np.all(np.abs(total - total.mean()) < 0.05 * total.mean())  # quiet, not bouncing
    assert r["grf"][:, 0].mean() == pytest.approx(r["grf"][:, 1].mean(), rel=0.1)  # symmetric


def test_back_load_is_carried_by_the_feet() -> None:
    exo = sim.SimulatedExo("loadcarry-2dof", PATIENT, "overground", back_load_kg=20.0)
    total = _stand(exo)["grf"].sum(axis=1).mean()
    assert total == pytest.approx(_expected_weight_n("loadcarry-2dof", 20.0), rel=0.05)


def test_30_pct_support_leaves_70_pct_on_the_feet() -> None:
    exo = sim.SimulatedExo("full-7dof", PATIENT, "overground", body_weight_support_pct=30.0)
    r = _stand(exo)
    w = _expected_weight_n("full-7dof")
    assert r["grf"].sum(axis=1).mean() == pytest.approx(0.7 * w, rel=0.05)
    assert r["harness"].mean() == pytest.approx(0.3 * w, rel=0.05)


def test_centre_of_pressure_stays_under_the_feet() -> None:
    exo = sim.SimulatedExo("full-7dof", PATIENT, "overground")
    r = _stand(exo)
    length, width = exo.spec.foot_length_m, exo.spec.foot_width_m
    cop = r["cop_foot"]
    # inside each sole: heel 23 % of the foot length behind the ankle, toes 77 % ahead
    assert np.all(cop[:, 0] > -0.23 * length) and np.all(cop[:, 0] < 0.77 * length)
    assert np.all(np.abs(cop[:, 1]) < 0.5 * width)
    # static equilibrium: the net CoP is the CoM's ground projection, moved by the balance
    # assist's torque on the pelvis (moment balance about the CoM: p_x = c_x + τ_y/F_z)
    fz = r["grf"].sum(axis=1)
    expected = (
        r["com"][:, :2] + np.stack([r["assist"][:, 1], -r["assist"][:, 0]], axis=1) / fz[:, None]
    )
    np.testing.assert_allclose(r["cop_world"][:, :2], expected, atol=0.003)
    assert np.all(np.abs(r["cop_world"][:, 0] - r["com"][:, 0]) < 0.05)
